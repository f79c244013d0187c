"""The two-stage camera baseline (divla_drake/localizer.py): its labels and geometry agree with
the recorded poses, its checkpoint loads into a policy on views alone, and bad input is named."""

import types

import numpy as np
import pytest
import torch

from divla_drake import localizer
from divla_drake.kinematics import PandaKinematics
from divla_drake.models.perception.localizer import HeatmapLocalizer
from divla_drake.perception import rotation as rotations
from divla_drake.perception import triangulation
from divla_drake.perception.camera import camera_mounts, camera_poses, project
from divla_drake.perception.localizer import Localizer
from divla_drake.policies.localized import LocalizedPolicy
from divla_drake.policies.resolve import PolicyLoadError, resolve_policy
from divla_drake.policies.slot_policy import PrivilegedPolicy
from divla_drake.scenario import load_scenario
from divla_drake.training import localizer as trainer
from divla_drake.training import slot_policy as slot_trainer

Q = np.array([0.1, -0.4, 0.0, -2.3, 0.0, 2.0, 0.8, 0.04])


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _views_at(q):
    cameras = load_scenario("sorting").cameras
    return cameras, camera_poses(cameras, camera_mounts(cameras), PandaKinematics().fk(q[:7]))


def test_the_rays_of_projected_points_meet_at_them_and_one_ray_meets_the_prior_height():
    cameras, X_WC = _views_at(Q)
    rng = np.random.default_rng(0)
    p = rng.uniform([0.35, -0.3, 0.0], [0.65, 0.25, 0.1], (20, 3))
    uv = project(cameras, X_WC, p, crop_area=1.0)
    seen = ~np.isnan(uv[..., 0])
    assert seen[:2].all()  # the fixed cameras see the whole table
    dirs = triangulation.pixel_rays(cameras, X_WC, np.nan_to_num(uv))
    for m in range(len(p)):
        w = seen[:, m].astype(float)
        est = triangulation.triangulate(X_WC[:, :3, 3], dirs[:, m], w, z_prior=0.5, prior_weight=0.0)
        np.testing.assert_allclose(est, p[m], atol=1e-6)
        # One view: depth from the height prior.
        one = triangulation.triangulate(X_WC[:1, :3, 3], dirs[:1, m], np.ones(1), z_prior=p[m, 2])
        np.testing.assert_allclose(one, p[m], atol=1e-6)


def test_an_outlying_view_is_dropped_and_two_that_disagree_give_nothing():
    cameras, X_WC = _views_at(Q)
    p = np.array([0.5, -0.05, 0.02])
    wrong = p + [0.08, 0.05, 0.0]
    uv = project(cameras, X_WC, np.stack([p, wrong]), crop_area=1.0)
    assert not np.isnan(uv[:2]).any()
    uv[2, 0] = [0.1, 0.1]  # the wrist view finds it elsewhere
    dirs = triangulation.pixel_rays(cameras, X_WC, np.nan_to_num(uv[:, :1]))[:, 0]
    est, w = triangulation.robust_triangulate(X_WC[:, :3, 3], dirs, np.ones(3), z_prior=0.0)
    np.testing.assert_allclose(est, p, atol=1e-4)
    assert list(w) == [1.0, 1.0, 0.0]
    est, _ = triangulation.robust_triangulate(X_WC[1:, :3, 3], dirs[1:], np.ones(2), z_prior=0.0)
    assert est is None


def test_a_held_object_seen_by_one_view_is_put_at_the_tcp_not_on_the_table():
    grasp = np.array([0.069, 0.378, -0.061, -2.385, 0.06, 2.761, 0.742, 0.0])  # TCP 6 cm over (0.5, 0)
    cameras, X_WC = _views_at(grasp)
    tcp = PandaKinematics().fk(grasp[:7])[:3, 3]
    uv = project(cameras, X_WC, tcp[None], crop_area=1.0)  # (V, 1, 2)
    assert not np.isnan(uv[0, 0, 0])
    out = {"visible": np.array([[[1.0], [0.0], [0.0]]]), "uv": np.nan_to_num(uv)[None],
           "rot": np.tile([1.0, 0.0, 1.0, 0.0], (1, 3, 1, 1))}
    loc = Localizer(HeatmapLocalizer(1, 3, width=8, rot_dim=4), identities=["x"], cameras=cameras,
                              z_rest=[0.0])
    closed, opened = grasp.copy(), grasp.copy()
    closed[7], opened[7] = 0.02, 0.08
    np.testing.assert_allclose(loc.world_poses(out, closed)["x"][:3, 3], tcp, atol=1e-6)
    assert loc.views == {"x": ["front"]}
    assert abs(loc.world_poses(out, opened)["x"][2, 3]) < 1e-3  # open: it rests on the table


def test_a_station_with_moved_cameras_hands_the_localizer_their_calibration():
    shifted = load_scenario("sorting").with_camera_shift().cameras
    trained, _ = _views_at(Q)
    X_WC = camera_poses(shifted, camera_mounts(shifted), PandaKinematics().fk(Q[:7]))
    p = np.array([0.5, -0.05, 0.0])
    uv = project(shifted, X_WC, p[None], crop_area=1.0)  # where the moved cameras see it
    seen = ~np.isnan(uv[:, 0, 0])
    assert seen[:2].all()
    out = {"visible": seen[None, :, None].astype(float), "uv": np.nan_to_num(uv)[None],
           "rot": np.tile([1.0, 0.0, 1.0, 0.0], (1, 3, 1, 1))}
    loc = Localizer(HeatmapLocalizer(1, 3, width=8, rot_dim=4), identities=["x"], cameras=trained,
                              z_rest=[0.0])
    assert loc.world_poses(out, Q) == {} or np.linalg.norm(loc.world_poses(out, Q)["x"][:3, 3] - p) > 0.02
    stub = types.SimpleNamespace(model=types.SimpleNamespace(config=types.SimpleNamespace(identities=["x"])),
                                 reset=lambda seed: None)
    policy = LocalizedPolicy(stub, loc)
    policy.use_cameras(list(reversed(shifted)))  # matched by name, not order
    assert [c.name for c in loc.cameras] == [c.name for c in trained]
    np.testing.assert_allclose(loc.world_poses(out, Q)["x"][:3, 3], p, atol=1e-4)
    with pytest.raises(ValueError, match="trained on camera 'front'"):
        loc.use_cameras(shifted[1:])
    small = [type(c)(**{**vars(c), "width": 112, "height": 112}) for c in shifted]
    with pytest.raises(ValueError, match="trained at 224x224"):
        loc.use_cameras(small)


@pytest.mark.slow
@pytest.mark.parametrize("rotation", sorted(rotations.ROTATIONS))
def test_true_labels_give_back_the_recorded_poses(expert_dir, rotation):
    """Labels -> world poses is the identity: image points, camera-frame rotation features and
    the wrist camera's pose through FK are one consistent geometry (the objects stand upright,
    so the yaw labels lose nothing either)."""
    cameras = load_scenario("sorting").cameras
    ds, ids, samples, labels = trainer.load_labels(expert_dir, cameras=cameras, stride=3, rotation=rotation,
                                                     progress=False)
    assert len(ids) == 1 and labels["uv"].shape == (len(samples), 3, 1, 2)
    assert labels["rot"].shape == (len(samples), 3, 1, rotations.ROTATIONS[rotation])
    net = HeatmapLocalizer(1, 3, width=8, rot_dim=rotations.ROTATIONS[rotation])
    loc = Localizer(net, identities=ids, cameras=cameras, rotation=rotation,
                              z_rest=[float(np.nanmedian(labels["p_W"][:, 0, 2]))])
    checked = 0
    for i, (e, k) in enumerate(samples):
        seen = ~np.isnan(labels["uv"][i, :, 0, 0])
        out = {"visible": seen[None, :, None].astype(float), "uv": np.nan_to_num(labels["uv"][i:i + 1]),
               "rot": labels["rot"][i:i + 1].astype(float)}
        poses = loc.world_poses(out, ds.episodes[e]["state"][k])
        if not seen.any():
            assert poses == {}
            continue
        X = poses[ids[0]]
        tol = 5e-4 if seen.sum() > 1 else 0.05  # the weak height prior pulls a lifted object by ~0.1 mm
        np.testing.assert_allclose(X[:3, 3], labels["p_W"][i, 0], atol=tol)
        R = labels["R_W"][i, 0]
        if rotation == "6d":
            np.testing.assert_allclose(X[:3, :3], R, atol=1e-5)
        else:  # the yaw is exact; only the tilt (up to ~9 degrees, in the hand) is dropped
            d = np.arctan2(X[1, 0], X[0, 0]) - np.arctan2(R[1, 0], R[0, 0])
            assert abs(np.angle(np.exp(1j * d))) < 1e-6
            off = np.arccos(np.clip((np.trace(X[:3, :3].T @ R) - 1) / 2, -1, 1))
            assert off <= np.arccos(np.clip(R[2, 2], -1, 1)) * 1.5 + 1e-6
        checked += seen.sum() > 1
    assert checked > 10


def test_yaw_votes_resolve_the_half_turn_from_the_single_angle_and_name_a_bad_kind():
    _, X_WC = _views_at(Q)
    for yaw in (0.3, 2.0, -2.8):
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        f = rotations.yaw_features(R[None], X_WC)[:, 0]  # (V, 4)
        np.testing.assert_allclose(rotations.decode_rotation("yaw", f, np.ones(3), X_WC), R, atol=1e-9)
        # A symmetric-looking object: no single-angle vote, faint evidence for one half.
        weak = f.copy()
        weak[:, :2] *= 0.05
        np.testing.assert_allclose(rotations.decode_rotation("yaw", weak, np.ones(3), X_WC), R, atol=1e-9)
    with pytest.raises(ValueError, match="unknown rotation labels 'euler'"):
        rotations.rotation_features("euler", R[None], X_WC)


@pytest.mark.slow
def test_a_trained_localizer_drives_the_privileged_policy_from_the_views(expert_dir, tmp_path):
    metrics = trainer.run(expert_dir, steps=2, out=tmp_path / "loc", batch_size=2, width=8, stride=10,
                            val_episodes=0, threads=1, progress=False)
    assert metrics["val"] is None and (tmp_path / "loc" / "log.csv").is_file()
    # Fine-tuning starts from the checkpoint's weights; a mismatched one is named.
    tuned = trainer.run(expert_dir, steps=1, out=tmp_path / "tuned", batch_size=2, stride=10, val_episodes=0,
                          threads=1, progress=False, init=tmp_path / "loc", rot_weight=1.0, lr=0.0)
    assert tuned["init"] == str(tmp_path / "loc") and tuned["rot_weight"] == 1.0
    a, b = (torch.load(d / "localizer.pt", weights_only=True)["state_dict"] for d in (tmp_path / "loc", tmp_path / "tuned"))
    assert torch.equal(a["heat.weight"], b["heat.weight"])  # lr 0: the start weights, unchanged
    errors = trainer.evaluate_checkpoint(tmp_path / "loc", expert_dir, stride=10, progress=False)
    assert errors["present"] > 0 and errors["missed"] + errors["resting"] + errors["lifted"] == errors["present"]
    assert localizer.main(["--data", str(expert_dir), "--evaluate", str(tmp_path / "nowhere")]) == 2
    slot_trainer.run(expert_dir, out=tmp_path / "p", steps=2, batch_size=8, threads=1, hidden_dim=32, progress=False)
    policy = resolve_policy(f"{tmp_path / 'p'}?localizer={tmp_path / 'loc'}")
    assert isinstance(policy, LocalizedPolicy) and not policy.observes_object_poses

    from pydrake.systems.analysis import Simulator

    from divla_drake.scenario import SortingScenario
    from divla_drake.sorting_scene import sample_layout
    from divla_drake.station import make_station
    from divla_drake.systems.privileged_policy_system import PrivilegedPolicySystem

    scenario = SortingScenario().replace(setting="seen")
    station = make_station(scenario, sample_layout(scenario, 3), policy)
    assert not isinstance(station.policy, PrivilegedPolicySystem)  # no plant poses for it
    seen = []
    infer = policy.localizer.__call__
    policy.localizer = type("Spy", (), {"__call__": lambda self, images, q: seen.append(images) or infer(images, q)})()
    sim = Simulator(station.diagram)
    station.initialize(sim.get_mutable_context())
    policy.reset(3)
    sim.AdvanceTo(scenario.settle_time + 0.85)
    assert len(seen) == 2 and sorted(seen[0]) == ["front", "side", "wrist"]
    assert seen[0]["front"].shape == (224, 224, 3) and seen[0]["front"].dtype == np.uint8
    assert set(policy.last_poses) <= set(policy.policy.model.config.identities)


@pytest.mark.slow
def test_bad_localizer_options_name_the_problem(expert_dir, tmp_path):
    slot_trainer.run(expert_dir, out=tmp_path / "p", steps=2, batch_size=8, threads=1, hidden_dim=32, progress=False)
    with pytest.raises(PolicyLoadError, match="does not exist"):
        resolve_policy(f"{tmp_path / 'p'}?localizer={tmp_path / 'nowhere'}")
    (tmp_path / "empty").mkdir()
    with pytest.raises(PolicyLoadError, match="holds no localizer.pt"):
        resolve_policy(f"{tmp_path / 'p'}?localizer={tmp_path / 'empty'}")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "localizer.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(PolicyLoadError, match="not a readable localizer checkpoint"):
        resolve_policy(f"{tmp_path / 'p'}?localizer={tmp_path / 'bad'}")
    with pytest.raises(PolicyLoadError, match="one or the other"):
        resolve_policy(f"{tmp_path / 'p'}?localizer={tmp_path / 'bad'}&position_noise=0.01")


@pytest.mark.slow
def test_a_pipeline_directory_pairs_a_policy_with_its_localizer(expert_dir, tmp_path):
    import json

    from divla_drake.policies.resolve import PIPELINE_FILE

    pipe = tmp_path / "pipe"
    slot_trainer.run(expert_dir, out=pipe / "policy", steps=2, batch_size=8, threads=1, hidden_dim=32, progress=False)
    trainer.run(expert_dir, steps=1, out=pipe / "localizer", batch_size=2, width=8, stride=10, val_episodes=0,
                  threads=1, progress=False)
    (pipe / PIPELINE_FILE).write_text(json.dumps({"policy": "policy", "localizer": "localizer"}))
    policy = resolve_policy(str(pipe))
    assert isinstance(policy, LocalizedPolicy) and policy.track
    assert list(policy.policy.model.config.identities) == list(policy.localizer.identities)
    assert not resolve_policy(f"{pipe}?track=0").track  # options still apply to the pairing
    with pytest.raises(PolicyLoadError, match=r"pass them to its policy alone, .*policy\?position_noise"):
        resolve_policy(f"{pipe}?position_noise=0.02")
    (pipe / PIPELINE_FILE).write_text(json.dumps({"policy": "policy", "localizer": "elsewhere"}))
    with pytest.raises(PolicyLoadError, match="elsewhere, which does not exist"):
        resolve_policy(str(pipe))
    (pipe / PIPELINE_FILE).write_text(json.dumps({"policy": "policy"}))
    with pytest.raises(PolicyLoadError, match="is not a policy pipeline"):
        resolve_policy(str(pipe))


@pytest.mark.slow
def test_tracking_keeps_hidden_objects_and_drops_one_off_detections(expert_dir, tmp_path):
    slot_trainer.run(expert_dir, out=tmp_path / "p", steps=2, batch_size=8, threads=1, hidden_dim=32, progress=False)
    priv = PrivilegedPolicy.from_checkpoint(tmp_path / "p")
    (name,) = priv.model.config.identities
    X, ghost = np.eye(4), np.eye(4)
    X[:3, 3], ghost[:3, 3] = [0.5, 0.1, 0.02], [0.4, -0.2, 0.02]
    twin = X.copy()
    twin[:3, 3] += [0.01, 0.0, 0.0]  # the same object found as a second identity
    frames = [{name: X}, {name: X, "phantom": ghost}, {}, {name: X, "phantom": ghost, "twin": twin}]

    class Scripted:
        identities = [name, "phantom", "twin"]

        def __init__(self):
            self.i = 0

        def __call__(self, images, q):
            self.i += 1
            return frames[self.i - 1]

    obs = {"images": {}, "state": Q, "joint_state": np.concatenate([Q, np.zeros(8)])}
    seen = []
    for track in (True, False):
        policy = LocalizedPolicy(priv, Scripted(), track=track)
        policy.reset(1)
        seen.append([])
        for _ in frames:
            policy.infer(obs)
            seen[-1].append(sorted(policy.last_poses))
    # Tracked: the object stays while the arm hides it (query 3); the phantom, found in 2 of 4
    # queries, never has a majority; the twin is explained away by the object found more often.
    # Untracked: exactly what each query found.
    assert seen[0] == [[name], [name], [name], [name]]
    assert seen[1] == [[name], ["phantom", name], [], ["phantom", name, "twin"]]
    with pytest.raises(PolicyLoadError, match="pass localizer=LOC"):
        resolve_policy(f"{tmp_path / 'p'}?track=0")
