"""Object poses recorded in an episode's MCAP (``/objects/poses``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from divla_drake.cli import UsageError


def read_object_poses(path: Path, *, rotations: bool = False):
    """The recorded object positions of one episode: times (K,), body names [m], xyz (K, m, 3),
    and with ``rotations`` also the quaternions (K, m, 4), w x y z."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from divla_drake.systems.mcap_recorder import OBJECT_POSES_TOPIC, log_time_offset_ns

    t, names, xyz, quat = [], None, [], []
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            offset_ns = log_time_offset_ns(reader)  # sim time, as read_episode gives it
            for _, _, message, decoded in reader.iter_decoded_messages(topics=[OBJECT_POSES_TOPIC]):
                names = names or [tf.child_frame_id for tf in decoded.transforms]
                t.append((message.log_time - offset_ns) * 1e-9)
                xyz.append([[tf.translation.x, tf.translation.y, tf.translation.z]
                            for tf in decoded.transforms])
                quat.append([[tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z]
                             for tf in decoded.transforms])
    except Exception as e:  # noqa: BLE001 - any damage reads as "unusable episode"
        raise UsageError(f"{path} is not a readable MCAP episode ({type(e).__name__}: {e}); "
                         "re-collect it") from None
    if not t:
        raise UsageError(f"{path} has no {OBJECT_POSES_TOPIC} messages; re-collect it")
    out = np.array(t), names, np.array(xyz, float).reshape(len(t), len(names), 3)
    return out + (np.array(quat, float).reshape(len(t), len(names), 4),) if rotations else out
