"""The pixel DiVLA's frozen vision encoder at run time: views in, image tokens out.

Loads what divla_drake/training/category_encoder.py saves (``encoder.pt``) and turns the camera
images of one query into the (V, K, D) tokens the language model reads. It needs no camera
calibration: the cameras' specs it keeps name the views and their order, nothing more.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ENCODER_FILE = "encoder.pt"


class EncoderLoadError(ValueError):
    """An encoder directory that cannot be loaded (missing, cut or foreign file)."""


class FrozenEncoder:
    """A frozen :class:`CategoryEncoder` with its categories, colours and view order."""

    def __init__(self, net, *, categories, colours, cameras, meta=None, path=None):
        from divla_drake.models.perception.localizer import inference_copy

        self.net = net.eval().requires_grad_(False)
        self._fast = inference_copy(self.net)  # what a query runs: the same tokens, ~1.5x faster
        self.path = None if path is None else Path(path)  # the directory it was loaded from
        self.categories, self.colours = list(categories), list(colours)
        self.cameras, self.meta = list(cameras), dict(meta or {})

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @classmethod
    def load(cls, path: str | Path) -> FrozenEncoder:
        import torch

        from divla_drake.models.perception.category_encoder import CategoryEncoder
        from divla_drake.scenario import CameraSpec

        file = Path(path) / ENCODER_FILE
        if not file.is_file():
            raise EncoderLoadError(f"{path} has no {ENCODER_FILE}; train one with python -m divla_drake.encoder "
                                   f"train --data DIR --out {path}")
        try:
            saved = torch.load(file, map_location="cpu", weights_only=False)
            cfg = saved["config"]
            net = CategoryEncoder(len(cfg["categories"]), len(cfg["colours"]), len(cfg["cameras"]),
                                  width=cfg["width"], feat_dim=cfg["feat_dim"],
                                  tokens_per_view=cfg["tokens_per_view"])
            net.load_state_dict(saved["state_dict"])
            cameras = [CameraSpec(**c) for c in cfg["cameras"]]
        except Exception as e:  # noqa: BLE001 - any damage reads as "unusable encoder"
            raise EncoderLoadError(f"{file} is not a readable encoder ({type(e).__name__}: "
                                   f"{' '.join(str(e).split())[:160]}); copy it again or retrain it") from None
        return cls(net, categories=cfg["categories"], colours=cfg["colours"], cameras=cameras,
                   meta=saved.get("meta"), path=path)

    def views(self, images: dict) -> np.ndarray:
        """(V, 3, H, W) uint8 of the query's images ({camera: (H, W, 3) uint8}) in the encoder's order."""
        missing = [c for c in self.camera_names if c not in images]
        if missing:
            raise ValueError(f"the encoder reads cameras {self.camera_names}; the query lacks {missing}")
        return np.stack([np.asarray(images[c])[..., :3].transpose(2, 0, 1) for c in self.camera_names])

    def __call__(self, images: dict) -> np.ndarray:
        """(V, K, D) float32 image tokens of one query ({camera: (H, W, 3) uint8 RGB} as a station
        renders them), through the recorder's JPEG round trip: the training views were compressed."""
        import cv2
        import torch

        from divla_drake.perception.localizer import JPEG_QUALITY

        views = {}
        for name in self.camera_names:
            if name not in images:
                raise ValueError(f"the encoder reads cameras {self.camera_names}; the query lacks {name!r}")
            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(np.asarray(images[name])[..., 2::-1]),
                                   [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            views[name] = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
        x = torch.from_numpy(np.ascontiguousarray(self.views(views)))[None]
        return self._fast.tokens(x)[0].numpy().astype(np.float32)
