"""The gymnasium environments (divla_drake/gym.py): registration, spaces, seeding against eval,
bad actions, gymnasium's own checker."""

import gymnasium
import numpy as np
import pytest

import divla_drake.gym as divla_gym
from divla_drake.tasks import TASKS

ONE_OBJECT_SEED = 100_001  # a one-object `seen` layout (tests/conftest.py): the shortest episode


def make(task="sorting", **kwargs):
    return gymnasium.make(divla_gym.ENV_IDS[task], **kwargs)


def test_one_id_per_eval_task():
    assert set(divla_gym.ENV_IDS) == set(TASKS)
    assert divla_gym.ENV_IDS["sorting"] == "divla_drake/Sorting-v0"
    assert divla_gym.ENV_IDS["bin_picking"] == "divla_drake/BinPicking-v0"
    for name in divla_gym.ENV_IDS.values():
        assert gymnasium.spec(name).entry_point == "divla_drake.gym:DivlaEnv"
    # The module-qualified id imports divla_drake.gym itself (gymnasium 1.x has no plugins).
    env = gymnasium.make("divla_drake.gym:divla_drake/Multitask-v0", setting="flip_pot")
    assert env.unwrapped.scenario.task == "multitask" and env.unwrapped.scenario.setting == "flip_pot"


def test_bad_arguments_name_the_fix():
    with pytest.raises(ValueError, match=r"unknown setting 'sen' .*did you mean 'seen'"):
        make(setting="sen")
    with pytest.raises(ValueError, match=r"unknown task 'sortin' .*did you mean 'sorting'"):
        divla_gym.DivlaEnv("sortin")
    with pytest.raises(ValueError, match=r"render_camera 'frnt' .*did you mean 'front'"):
        make(render_camera="frnt")
    with pytest.raises(ValueError, match="unknown visual"):
        make(visual="fog")
    with pytest.raises(ValueError, match=r"seed must be >= 0"):
        make().reset(seed=-1)


def test_spaces_follow_the_rig_and_cameras():
    env = make().unwrapped
    cameras = env.scenario.cameras
    keys = {f"observation.images.{c.name}" for c in cameras}
    assert set(env.observation_space) == keys | {"observation.state", "observation.velocity", "task"}
    assert env.observation_space[f"observation.images.{cameras[0].name}"].shape == (
        cameras[0].height, cameras[0].width, 3)
    assert env.action_space.shape == (8,)  # 7 Panda joints and the finger gap
    assert env.metadata["render_fps"] == env.scenario.policy_rate_hz
    bimanual = make("bussing").unwrapped
    assert bimanual.action_space.shape == (14,)
    assert bimanual.observation_space["observation.state"].shape == (14,)
    assert make("multitask", setting="flip_pot").unwrapped.scenario.setting == "flip_pot"


@pytest.mark.slow
def test_reset_observation_and_bad_actions():
    env = make(render_mode="rgb_array")
    obs, info = env.reset(seed=ONE_OBJECT_SEED)
    assert obs in env.observation_space
    for key, space in env.observation_space.items():
        if key.startswith("observation.images."):
            assert obs[key].dtype == np.uint8 and obs[key].shape == space.shape
            assert obs[key].std() > 5  # a rendered scene, not a blank image
    assert obs["task"] == info["instruction"] == "Sort all items into corresponding areas"
    assert info["seed"] == ONE_OBJECT_SEED and info["outcomes"] == ["untouched"]
    u = env.unwrapped
    assert info["sim_time_s"] == pytest.approx(u.scenario.settle_time)  # the settle period ran
    frame = env.render()
    first = next(k for k in obs if k.startswith("observation.images."))
    np.testing.assert_array_equal(frame, obs[first])
    hold = obs["observation.state"].copy()
    lower, upper = u.action_space.low, u.action_space.high
    with pytest.raises(ValueError, match=r"action\[2\] = nan is not finite"):
        env.step(np.where(np.arange(8) == 2, np.nan, hold))
    too_far = hold.copy()
    too_far[0] = upper[0] + 0.1
    with pytest.raises(ValueError, match=r"action\[0\] = .* is outside the joint limits \[.*\]; send finite"):
        env.step(too_far)
    with pytest.raises(ValueError, match=r"action must have shape \(8,\)"):
        env.step(hold[:7])
    assert np.all(lower <= hold) and np.all(hold <= upper)  # the gripper starts open, at its limit
    # One step is one control period, and the commanded target is the station's action port.
    target = hold.copy()
    target[0] += 0.05
    obs, reward, terminated, truncated, info = env.step(target)
    assert info["sim_time_s"] == pytest.approx(u.scenario.settle_time + u.dt)
    np.testing.assert_array_equal(u.station.diagram.GetOutputPort("action").Eval(u._context), target)
    assert (reward, terminated, truncated) == (0.0, False, False)
    assert obs["observation.velocity"][0] > 0  # the interpolator moves joint 0 towards it
    env.close()
    with pytest.raises(RuntimeError, match="call reset"):
        env.unwrapped.step(target)


def _recording_expert(monkeypatch):
    """Makes every station's expert log, at each of its ticks, the joint state it sees and the
    action it sends (clipped into the limits, as its adapter does)."""
    import divla_drake.station as station_module

    log = []
    make_station = station_module.make_station

    def recording(*args, **kwargs):
        station = make_station(*args, **kwargs)
        expert = station.policy
        step = expert._step
        lower, upper = station.rig.action_limits()

        def logged(context, state):
            action, new = step(context, state)
            assert np.all(np.isfinite(action))
            log.append((expert.joint_state_port.Eval(context).copy(), np.clip(action, lower, upper)))
            return action, new

        expert._step = logged
        return station

    monkeypatch.setattr(station_module, "make_station", recording)
    return log


@pytest.mark.slow
def test_reset_seed_is_evals_episode(monkeypatch):
    """reset(seed=s) is the episode that `eval --seed s` runs first (`run_episode(scenario, s)`):
    the same objects, and the expert's actions replayed through the env give the same joint
    states, bit for bit, and the same outcomes."""
    from divla_drake.episode import run_episode

    env = make(setting="seen", images=False)  # no rendering: the physics is what is compared
    log = _recording_expert(monkeypatch)
    record = run_episode(env.unwrapped.scenario, ONE_OBJECT_SEED, "expert")
    monkeypatch.undo()
    assert record["error"] is None and len(log) > 10
    obs, info = env.reset(seed=ONE_OBJECT_SEED)
    assert [(o["name"], o["body"], o["goal"]) for o in info["objects"]] == [
        (o["name"], o["body"], o["goal"]) for o in record["objects"]]
    assert info["instruction"] == record["instruction"]
    total = 0.0
    for k, (state, action) in enumerate(log):
        np.testing.assert_array_equal(np.concatenate([obs["observation.state"], obs["observation.velocity"]]),
                                      state, err_msg=f"step {k}")
        obs, reward, terminated, truncated, info = env.step(action)
        total += reward
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert k == len(log) - 1  # it ends on eval's last tick
    assert info["outcomes"] == [o["outcome"] for o in record["objects"]] == ["correct"]
    assert total == info["n_correct"] == record["n_correct"] == 1 and info["is_success"]
    assert info["sim_time_s"] == pytest.approx(record["sim_time_s"], abs=1e-9)
    # Without a seed, reset draws a training seed (check_env tests that it is reproducible).
    _, info = env.reset()
    assert divla_gym.UNSEEDED_FROM <= info["seed"] < 2 ** 31
    env.close()


@pytest.mark.slow
def test_bimanual_bussing_steps_the_aloha_action():
    env = make("bussing", render_mode="rgb_array")
    obs, info = env.reset(seed=3)
    assert env.action_space.shape == (14,) and obs in env.observation_space
    obs, reward, terminated, truncated, info = env.step(obs["observation.state"])  # hold still
    assert obs in env.observation_space and (reward, terminated, truncated) == (0.0, False, False)
    assert len(info["outcomes"]) == len(info["objects"]) and "untouched" in info["outcomes"]
    assert env.render().shape == obs[f"observation.images.{env.unwrapped.render_camera}"].shape
    env.close()


# What gymnasium's checker says of any robot env whose action is a joint target in radians and
# whose joint rates are unbounded; a wrapper normalizes them for an RL library that wants it.
EXPECTED_WARNINGS = ("symmetric and normalized space", "minimum value is -infinity",
                     "maximum value is infinity")


@pytest.mark.slow
def test_gymnasium_check_env_passes():
    import warnings

    from gymnasium.utils.env_checker import check_env

    env = make(render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    others = [str(w.message) for w in caught if not any(e in str(w.message) for e in EXPECTED_WARNINGS)]
    assert others == []
    env.close()
