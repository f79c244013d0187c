"""Shared fixtures for the models tests: tiny models built in code, no downloads."""

import pytest
import torch

from divla_drake.models.divla.testing import make_untrained_model, micro_config


@pytest.fixture(autouse=True)
def _one_thread():
    # These networks are tiny, so intra-op threads gain little; on a 2-core machine shared with
    # other test or simulation processes, 2 OpenMP threads spin-wait and made a training step
    # ~16x slower (measured: 0.79 s vs 0.05 s). One thread is fast and predictable.
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_model():
    """The `tiny` DiVLA (random weights, dummy stats). Session-scoped: do not mutate it."""
    return make_untrained_model("tiny", seed=0)


@pytest.fixture()
def micro_model():
    """A fresh micro DiVLA (safe to mutate or train)."""
    return make_untrained_model(micro_config(), seed=0)
