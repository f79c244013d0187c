"""The pixel DiVLA's trainer command line (issue #36): the language model, action tokens and
diffusion decoder over a frozen encoder's cached image tokens.

    python -m divla_drake.collect sorting --scenario sorting_variety --settings seen --episodes 300 --out data/variety
    python -m divla_drake.encoder train --data data/variety --steps 2000 --out ckpt/encoder
    python -m divla_drake.encoder cache --encoder ckpt/encoder --data data/variety
    python -m divla_drake.train_pixel --data data/variety --tokens ckpt/encoder --steps 10000 --out ckpt/pixel

It is the slot-policy trainer (divla_drake/training/slot_policy.py) with the image tokens as the
observation: the same flags, with the pixel DiVLA's defaults (the LM encoder, tool-pose rows, the
MLP denoiser, joint velocities, lr 1e-3). ``--no-reasoning-injection`` trains the Table 8
ablation. Pair the result with its encoder in a pipeline directory, ``{"policy": "policy",
"encoder": "encoder"}``, or evaluate ``--policy 'ckpt/pixel?encoder=ckpt/encoder'``.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # why: divla_drake/privileged.py

from divla_drake import privileged  # noqa: E402


def build_parser():
    p = privileged.build_parser()
    p.prog, p.description = "python -m divla_drake.train_pixel", __doc__.split("\n\n")[0]
    p.set_defaults(encoder="lm", action_space="tcp", denoiser="mlp", velocity=True, lr=1e-3, threads=1)
    for action in p._actions:
        if action.dest == "tokens":
            action.required = True
    return p


def main(argv: list[str] | None = None) -> int:
    return privileged.main(argv, parser=build_parser())


if __name__ == "__main__":
    sys.exit(main())
