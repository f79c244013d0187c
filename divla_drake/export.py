"""Collected episodes in other tools' formats: `python -m divla_drake.export lerobot --data DIR --out DIR`.

``lerobot`` writes the ``ok`` episodes of a collect directory (divla_drake/collect.py) as a
LeRobotDataset v3.0 (divla_drake/data/lerobot.py says what each column holds), to be loaded by
``lerobot.datasets.LeRobotDataset(repo_id, root=OUT)``. Needs the ``export`` extra (pyarrow, and
imageio-ffmpeg for video).
"""

from __future__ import annotations

import argparse
import sys

from divla_drake.cli import UsageError
from divla_drake.data.lerobot import IMAGE_MODES, ExportError, export

FORMATS = ("lerobot",)


def run(fmt: str = "lerobot", *, data: str, out: str, images: str = "video", language_columns: bool = False,
        robot_type: str | None = None, progress: bool = True, quiet: bool = False) -> dict:
    """Exports ``data`` into ``out`` in format ``fmt``; returns the dataset's meta/info.json dict."""
    if fmt not in FORMATS:
        from divla_drake.errors import nearest

        raise UsageError(f"unknown format {fmt!r}{nearest(fmt, FORMATS)}; choose from {', '.join(FORMATS)}")
    try:
        info = export(data, out, images=images, language_columns=language_columns, robot_type=robot_type,
                      progress=progress)
    except ExportError as e:
        raise UsageError(str(e)) from None
    if not quiet:
        print(f"wrote a LeRobotDataset {info['codebase_version']} to {out}: {info['total_episodes']} episodes, "
              f"{info['total_frames']} frames at {info['fps']} fps, {info['total_tasks']} task(s), cameras as "
              f"{images}")
    return info


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.export", description=__doc__.splitlines()[0])
    p.add_argument("format", help=f"output format: {', '.join(FORMATS)}")
    p.add_argument("--data", required=True, help="a collect directory (MCAP episodes + index.jsonl)")
    p.add_argument("--out", required=True, help="a new (or empty) directory for the dataset")
    p.add_argument("--images", default="video", choices=IMAGE_MODES,
                   help="cameras as AV1 MP4 (LeRobot's default, lossy) or as PNG in the parquet (lossless)")
    p.add_argument("--language-columns", action="store_true",
                   help="also write LeRobot >= 0.6's language_persistent column (the phrases as subtask rows)")
    p.add_argument("--robot-type", default=None, help="info.json's robot_type (e.g. franka_panda)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        run(args.format, data=args.data, out=args.out, images=args.images, language_columns=args.language_columns,
            robot_type=args.robot_type, progress=not args.no_progress)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
