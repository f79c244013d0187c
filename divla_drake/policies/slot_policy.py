"""The slot policy at run time: a trained privileged-format checkpoint (models/baselines/slot_dp.py) as an
``infer(obs)`` policy on the object poses, and the observation helpers it shares with its trainer.

It sees the object poses (``obs["object_poses"]``), one slot per object identity of its data,
and the arm's tool pose from the joint state's forward kinematics. In a station those poses are
the plant's (systems/privileged_policy_system.py) or a camera localizer's estimates
(divla_drake/policies/localized.py). Training is divla_drake/privileged.py.
"""

from __future__ import annotations

import math
import zlib
from pathlib import Path

import numpy as np

from divla_drake.perception.labels import identity

# Scaled joint velocities are clipped to this many scales (a collision spike is not information).
VELOCITY_CLIP = 5.0


def observation_vector(identities, names, p_W, R_W, X_WT, velocity=None, velocity_scale=None,
                       absent_region=None) -> np.ndarray:
    """The flat observation (models/baselines/slot_dp.py) for bodies ``names`` at positions (m, 3) and
    rotations (m, 3, 3), with the tool at X_WT; identities not in ``identities`` are ignored, and
    objects in ``absent_region`` read as absent. With ``velocity_scale``, the joint ``velocity``
    divided by it follows."""
    from divla_drake.models.baselines.slots import OBJECT_FEATURES, slot_features

    slot = {n: j for j, n in enumerate(identities)}
    out = np.zeros((len(identities), OBJECT_FEATURES), np.float32)
    for name, p, R in zip(names, p_W, R_W):
        j = slot.get(identity(name))
        if j is not None:
            out[j] = slot_features(p, R, X_WT, absent_region)
    if velocity_scale is None:
        return out.reshape(-1)
    v = np.clip(np.asarray(velocity, float) / np.asarray(velocity_scale), -VELOCITY_CLIP, VELOCITY_CLIP)
    return np.concatenate([out.reshape(-1), v.astype(np.float32)])


def token_observation(tokens: np.ndarray, velocity=None, velocity_scale=None) -> np.ndarray:
    """The flat observation of the pixel DiVLA (models/baselines/pixel_divla.py): the (V, K, D) image tokens
    flattened, then, with ``velocity_scale``, the joint velocities divided by it (clipped)."""
    out = np.asarray(tokens, np.float32).reshape(-1)
    if velocity_scale is None:
        return out
    v = np.clip(np.asarray(velocity, float) / np.asarray(velocity_scale), -VELOCITY_CLIP, VELOCITY_CLIP)
    return np.concatenate([out, v.astype(np.float32)])


def tcp_rows(kin, q: np.ndarray) -> np.ndarray:
    """(..., 8) Panda joint rows [arm (7), gripper width] -> (..., TCP_DIM) tool-pose rows."""
    from divla_drake.models.baselines.tcp import tcp_vector

    q = np.asarray(q, float)
    X = np.array([kin.fk(row[:7]) for row in q.reshape(-1, q.shape[-1])]).reshape(*q.shape[:-1], 4, 4)
    return tcp_vector(X, q[..., 7])


def joint_rows(kin, rows: np.ndarray, q_start: np.ndarray) -> np.ndarray:
    """(H, TCP_DIM) tool-pose rows -> (H, 8) joint targets, by IK from ``q_start`` (7,) and then
    from each row's solution (a continuous path; a row IK cannot reach gets its best iterate)."""
    from divla_drake.models.baselines.tcp import pose_from_tcp_vector

    X, width = pose_from_tcp_vector(rows)
    out, q = [], np.asarray(q_start, float)
    for X_i, w in zip(X, width):
        q, _ = kin.ik(X_i, q)
        out.append(np.append(q, w))
    return np.asarray(out)


def sorted_region() -> tuple[float, ...]:
    """The world box in which a sorting object counts as sorted (the monitor's ``sector_at``), for
    ``--hide-sorted``."""
    from divla_drake.scenario import load_scenario
    from divla_drake.sorting_scene import sorting_box

    return sorting_box(load_scenario("sorting")).interior()



def trim_left_pad(text: dict) -> dict:
    """Drops the leading columns that are padding in every row of a left-padded text batch."""
    real = text["attention_mask"].any(0)
    first = int(real.nonzero()[0]) if bool(real.any()) else 0
    return {k: v[:, first:] for k, v in text.items()}



def set_ddim_steps(model, steps: float) -> None:
    """Makes ``model``'s decoder sample in ``steps`` DDIM steps (the ``ddim_steps`` policy option)."""
    cfg = model.config.decoder
    if not (float(steps).is_integer() and 1 <= steps <= cfg.num_train_timesteps):
        raise ValueError(f"ddim_steps must be a whole number in [1, {cfg.num_train_timesteps}] (the "
                         f"trained diffusion steps), got {steps}; the checkpoint's own is {cfg.num_inference_steps}")
    # The decoder holds the same config object: both read the new count.
    cfg.num_inference_steps = int(steps)


class PrivilegedPolicy:
    """A trained privileged policy as an ``infer(obs)`` policy that also reads ``obs["object_poses"]``
    ({body name: X_WO (4, 4)}), which systems/privileged_policy_system.py provides."""

    observes_object_poses = True

    def __init__(self, model, *, seed: int = 0, position_noise: float = 0.0, yaw_noise: float = 0.0,
                 hold: float = 1.0):
        """position_noise (m, per axis) and yaw_noise (rad, about the world z axis): standard
        deviations of a perception error, fixed per object and episode, on the object poses the
        policy sees (0: the true poses). hold (object-token DiVLA only): a newly generated phrase
        replaces the current one once it came out of ``hold`` queries in a row (1: every query's
        own phrase), a hysteresis against a phrase that flips at a subtask boundary."""
        import torch

        from divla_drake.kinematics import PandaKinematics

        for name, value in (("position_noise", position_noise), ("yaw_noise", yaw_noise)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0 (metres, radians), got {value}")
        self.model, self._kin = model, PandaKinematics()
        self._gen = torch.Generator().manual_seed(seed)
        self.position_noise, self.yaw_noise = float(position_noise), float(yaw_noise)
        if not (hold >= 1 and float(hold).is_integer()):
            raise ValueError(f"hold must be a whole number of queries >= 1, got {hold}")
        if hold > 1 and getattr(model.config, "lm", None) is None:
            raise ValueError("hold applies to a policy that reasons (an --encoder lm checkpoint)")
        self.hold, self._phrase, self._pending = int(hold), None, (None, 0)
        self._episode_seed, self._errors = int(seed), {}

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, ddim_steps: float | None = None, **noise) -> PrivilegedPolicy:
        """noise: ``position_noise``, ``yaw_noise`` and ``hold`` (see the constructor);
        ``ddim_steps``: sample in that many DDIM steps instead of the checkpoint's count (this
        freshly loaded model only)."""
        from divla_drake.models.baselines.checkpoint import load_privileged

        model = load_privileged(path)
        if ddim_steps is not None:
            set_ddim_steps(model, ddim_steps)
        return cls(model, **noise)

    def pose_error(self, name: str) -> tuple[np.ndarray, float]:
        """The perception error of body ``name`` in this episode: a position offset (3,) and a yaw
        (rad). A camera's estimate of a resting object is off by about the same amount in every
        frame, so it is drawn once per (episode seed, body), from its own stream: the diffusion
        noise is the same as without it, and the offset the same with or without yaw noise."""
        if name not in self._errors:
            self._errors[name] = np.random.default_rng([self._episode_seed, zlib.crc32(name.encode())]).normal(size=4)
        z = self._errors[name]
        return self.position_noise * z[:3], self.yaw_noise * float(z[3])

    @property
    def n_action_steps(self) -> int:
        return self.model.config.n_action_steps

    def fork(self) -> PrivilegedPolicy:
        """The same network and options with episode state of its own (generator, reasoning,
        perception errors): a policy server's connections must not share one."""
        return type(self)(self.model, seed=self._episode_seed, position_noise=self.position_noise,
                          yaw_noise=self.yaw_noise, hold=self.hold)

    def reset(self, seed: int) -> None:
        self._gen.manual_seed(int(seed))
        self._episode_seed, self._errors = int(seed), {}
        self._phrase, self._pending = None, (None, 0)

    def infer(self, obs: dict) -> dict:
        if "object_poses" not in obs:
            raise ValueError("the privileged policy needs obs['object_poses'] ({body: X_WO}); run it in a "
                             "station (make_station wires systems/privileged_policy_system.py)")
        state = np.asarray(obs["state"], np.float32)
        names = list(obs["object_poses"])
        X = np.array([obs["object_poses"][k] for k in names], float).reshape(-1, 4, 4)
        if self.position_noise or self.yaw_noise:
            for i, k in enumerate(names):
                dp, yaw = self.pose_error(k)
                c, s = math.cos(yaw), math.sin(yaw)
                X[i, :3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ X[i, :3, :3]
                X[i, :3, 3] += dp
        cfg = self.model.config
        X_tool = self._kin.fk(state[:7])
        vec = observation_vector(cfg.identities, names, X[:, :3, 3], X[:, :3, :3], X_tool,
                                 self._velocity(obs, state), cfg.velocity_scale, cfg.absent_region)
        return self.act(vec, obs)

    def _velocity(self, obs: dict, state: np.ndarray) -> np.ndarray | None:
        if self.model.config.velocity_scale is None:
            return None
        return np.asarray(obs["joint_state"], float)[len(state):2 * len(state)]

    def _held(self, generated: list[list[int]]) -> list[list[int]]:
        """Phrase hysteresis: a new phrase replaces the held one after ``hold`` queries in a row."""
        new = tuple(generated[0])
        seen, count = self._pending
        count = count + 1 if new == seen else 1
        self._pending = (new, count)
        if self._phrase is None or count >= self.hold:
            self._phrase = new
        return [list(self._phrase)]

    def act(self, vec: np.ndarray, obs: dict) -> dict:
        """The reasoning and the joint-target chunk for the flat observation ``vec`` (object slots
        or image tokens, then velocities) and the query's state and instruction."""
        import torch

        from divla_drake.models.baselines.tcp import tcp_vector

        cfg = self.model.config
        state = np.asarray(obs["state"], np.float32)
        X_tool = self._kin.fk(state[:7])
        tcp = cfg.action_space == "tcp"
        model_state = tcp_vector(X_tool, state[7]) if tcp else state
        obs_t, state_t = torch.from_numpy(vec)[None], torch.from_numpy(model_state)[None]
        reasoning = ""
        if cfg.lm is not None:  # DiVLA over object tokens: it reasons, then acts
            instruction = [str(obs.get("instruction", ""))]
            out = self.model.predict(obs_t, state_t, instruction, generator=self._gen,
                                     reasoning=self._held if self.hold > 1 else None)
            chunk, reasoning = out["actions"][0].numpy(), out["reasoning"][0]
        else:
            chunk = self.model.predict_action_chunk(obs_t, state_t, generator=self._gen)[0].numpy()
        return {"reasoning": reasoning, "actions": joint_rows(self._kin, chunk, state[:7]) if tcp else chunk}

