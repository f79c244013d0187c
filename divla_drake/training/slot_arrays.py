"""The slot-policy trainer's data step: every training sample of a `collect` directory in memory,
with object slots from the recorded poses or a frozen encoder's cached image tokens, and the
labels the training-only heads learn from (training/slot_policy.py trains on them)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from divla_drake.cli import UsageError
from divla_drake.data.index import labelled_ticks
from divla_drake.perception.geometry import quat_to_matrix
from divla_drake.perception.labels import identity


def build_arrays(data: str | Path, horizon: int, identities=None, progress: bool = True,
                 velocity_scale=None, action_space: str = "joint", absent_region=None,
                 tokens: dict | None = None) -> dict:
    """Every training sample of ``data`` in memory: obs (N, F), state (N, S), actions (N, H, D),
    action_is_pad (N, H), subgoal (N, D) (the action row at the end of each sample's phrase),
    velocity (N, S), instruction and reasoning (N strings each), pointer_target (N, V) and
    pointer_yaw (N, V, 2) with tokens (training/category_encoder.py :func:`pointer_targets`,
    :func:`pointer_yaws`; else None), the
    identities (their slot order), and the EpisodeDataset they come from (its normalization
    statistics) with its fingerprint. ``velocity_scale``: "data" (each joint's velocity std), given
    scales, or None (no velocity in obs); the scales used are returned as ``velocity_scale``.

    ``tokens`` (training/category_encoder.py :func:`load_token_cache`): obs are the cached image tokens of the ticks it holds
    (and only those ticks are samples), the identities the encoder's categories."""

    from divla_drake.data.dataset import NO_IMAGES, EpisodeDataset, chunk_ticks, recorded_cameras
    from divla_drake.kinematics import PandaKinematics
    from divla_drake.policies.slot_policy import observation_vector, tcp_rows, token_observation

    # The ticks, states and actions only: no frame is decoded (image_size is only fingerprinted).
    ds = EpisodeDataset(data, image_size=96, camera_names=recorded_cameras(data), horizon=horizon,
                        cache=NO_IMAGES, progress=progress)
    poses = []
    for ep in ds.episodes:
        # The dataset decoded the poses and velocities with the rest of each file.
        op, jv = ep["object_poses"], ep["joint_velocity"]
        if not len(op["t"]):
            raise UsageError(f"{ds.data_dir / ep['file']} has no object poses; re-collect it")
        t, names, xyz, quat = op["t"], list(op["names"]), op["poses"][..., :3], op["poses"][..., 3:]
        i = np.clip(np.searchsorted(t, ep["t"] + 1e-6, side="right") - 1, 0, len(t) - 1)
        j = np.clip(np.searchsorted(jv["t"], ep["t"] + 1e-6, side="right") - 1, 0, None)
        poses.append((names, xyz[i], quat_to_matrix(quat[i]), np.asarray(jv["velocity"], np.float32)[j]))
    if identities is None:
        identities = tokens["categories"] if tokens is not None else \
            sorted({identity(n) for names, _, _, _ in poses for n in names})
    if isinstance(velocity_scale, str) and velocity_scale == "data":
        v = np.concatenate([vel[ep["start"]:] for ep, (_, _, _, vel) in zip(ds.episodes, poses)])
        velocity_scale = tuple(float(s) for s in np.maximum(v.std(0), 1e-3))
    kin = PandaKinematics()  # the arm's base is the world origin in every station
    obs, state, actions, pad, velocity, instruction, reasoning, subgoal = [], [], [], [], [], [], [], []
    where, pointer, yaw = [], [], []  # (episode, tick) of each sample; with tokens the pointer's targets
    from divla_drake.models.baselines.tcp import tcp_vector
    from divla_drake.perception.camera import camera_mounts
    from divla_drake.training.category_encoder import pointer_targets, pointer_yaws, token_rows

    mounts = None if tokens is None else camera_mounts(tokens["cameras"])

    tcp = action_space == "tcp"
    for e, (ep, (names, xyz, R, vel)) in enumerate(zip(ds.episodes, poses)):
        n = len(ep["t"])
        if tokens is not None:
            ks, ep_tokens = token_rows(tokens, ep, data)  # the labelled ticks that the cache holds
        else:
            ks = labelled_ticks(ep)
        if not len(ks):  # a recovery episode that ended before its handover: no expert labels
            continue
        X_tool = [kin.fk(ep["state"][k][:7]) for k in ks]
        if tokens is not None:
            obs += [token_observation(t, vel[k], velocity_scale) for k, t in zip(ks, ep_tokens)]
            ends = ep["subtask_end"][ks]
            end_ticks, row = np.unique(ends, return_inverse=True)  # one FK per phrase end, not per sample
            tool_end = np.array([kin.fk(ep["state"][k][:7])[:3, 3] for k in end_ticks])[row]
            pointer.append(pointer_targets(ep_tokens, X_tool, xyz[ks], xyz[ends], tool_end, tokens["cameras"], mounts))
            yaw.append(pointer_yaws(pointer[-1], X_tool, R[ks], xyz[ends], tool_end, tokens["cameras"], mounts))
        else:
            obs += [observation_vector(identities, names, xyz[k], R[k], X, vel[k], velocity_scale, absent_region)
                    for k, X in zip(ks, X_tool)]
        # Tool rows once per tick, before chunking (each tick's action is in up to H chunks).
        state.append(tcp_vector(np.array(X_tool), ep["state"][ks, 7]) if tcp else ep["state"][ks])
        velocity.append(vel[ks])
        where += [(e, int(k)) for k in ks]
        instruction += [ep["instruction"]] * len(ks)
        reasoning += [str(r) for r in ep["reasoning"][ks]]
        ep_actions = tcp_rows(kin, ep["actions"]) if tcp else ep["actions"]
        actions.append(ep_actions[chunk_ticks(ks, n, horizon)])
        subgoal.append(ep_actions[ep["subtask_end"][ks]])
        pad.append(ks[:, None] + np.arange(horizon) >= n)
    state, actions = np.concatenate(state).astype(np.float32), np.concatenate(actions).astype(np.float32)
    return {"obs": np.stack(obs), "state": state, "actions": actions, "action_is_pad": np.concatenate(pad),
            "subgoal": np.concatenate(subgoal).astype(np.float32),
            "velocity": np.concatenate(velocity), "velocity_scale": velocity_scale,
            "instruction": instruction, "reasoning": reasoning, "where": np.array(where, np.int64).reshape(-1, 2),
            "identities": list(identities), "fingerprint": ds.fingerprint(), "dataset": ds,
            "image_tokens": None if tokens is None else tuple(tokens["tokens"].shape[1:]),
            "pointer_target": np.concatenate(pointer) if pointer else None,
            "pointer_yaw": np.concatenate(yaw) if yaw else None}
