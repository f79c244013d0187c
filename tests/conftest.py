"""Fixtures shared by the test modules (tests/models/conftest.py has the network's)."""

import pytest

from divla_drake import collect

ONE_OBJECT_SEED = 100_001  # a one-object `seen` layout, see tests/test_collect.py
# Fixtures that record a real episode: a test that uses one is slow, marked or not.
EPISODE_FIXTURES = frozenset({"expert_dir"})


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Marks `slow` every test that uses an episode-recording fixture (directly or through
    another fixture), so `pytest -m "not slow"` never records an episode."""
    for item in items:
        if EPISODE_FIXTURES & set(getattr(item, "fixturenames", ())) and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def expert_dir(tmp_path_factory):
    """One recorded expert episode of ONE_OBJECT_SEED (a module may define its own expert_dir)."""
    out = tmp_path_factory.getbasetemp() / "expert_seen_one_object"
    summary = collect.run("sorting", episodes=1, settings="seen", seed=ONE_OBJECT_SEED, out=out,
                          progress=False, quiet=True)
    assert summary["ok"] == 1
    return out
