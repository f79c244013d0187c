"""Every entry point that runs torch on the shared CPU sets OpenMP's passive wait policy before
torch loads it (libgomp reads the variable once, at load): spin-waiting threads made training
~1.7x slower beside a one-worker eval (divla_drake/privileged.py)."""

import os
import subprocess
import sys

import pytest

PROBE = """
import builtins, importlib, os, sys
real = builtins.__import__
seen = []
def probe(name, *args, **kwargs):
    if name.split('.')[0] == 'torch' and 'torch' not in sys.modules and not seen:
        seen.append(os.environ.get('OMP_WAIT_POLICY'))
    return real(name, *args, **kwargs)
builtins.__import__ = probe
importlib.import_module(sys.argv[1])
import torch  # noqa: F401 - a module that loads torch lazily still has set it by now
print(seen[0] if seen else os.environ.get('OMP_WAIT_POLICY'))
"""


def _policy_at_torch_load(module: str, env: dict) -> str:
    out = subprocess.run([sys.executable, "-c", PROBE, module], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip().splitlines()[-1]


@pytest.mark.parametrize("module", ["divla_drake.train", "divla_drake.privileged", "divla_drake.pretrain_vision",
                                    "divla_drake.eval", "divla_drake.serve", "divla_drake.bench"])
def test_passive_before_torch_loads(module):
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    assert _policy_at_torch_load(module, env) == "PASSIVE"


def test_user_choice_kept():
    assert _policy_at_torch_load("divla_drake.privileged", {**os.environ, "OMP_WAIT_POLICY": "ACTIVE"}) == "ACTIVE"
