"""Fixtures shared by the test modules (tests/models/conftest.py has the network's)."""

import pytest

from divla_drake import collect

ONE_OBJECT_SEED = 100_001  # a one-object `seen` layout, see tests/test_collect.py


@pytest.fixture(scope="session")
def expert_dir(tmp_path_factory):
    """One recorded expert episode of ONE_OBJECT_SEED (a module may define its own expert_dir)."""
    out = tmp_path_factory.getbasetemp() / "expert_seen_one_object"
    summary = collect.run("sorting", episodes=1, settings="seen", seed=ONE_OBJECT_SEED, out=out,
                          progress=False, quiet=True)
    assert summary["ok"] == 1
    return out
