"""Helpers shared by the fault-injection cases (issue #37)."""

import pytest


def _header(scenario_file=None, policy="expert", **flags) -> str:
    from divla_drake.eval import DEFAULT_EPISODE_TIMEOUT_S
    from divla_drake.results import manifest_line, run_manifest
    from divla_drake.scenario import load_scenario

    args = dict(task="sorting", scenario=load_scenario("sorting", filename=scenario_file), policy=policy,
                visual="none", camera_shift=False, intervene=None, n_action_steps=None,
                episode_timeout_s=DEFAULT_EPISODE_TIMEOUT_S)
    return manifest_line(run_manifest(**{**args, **flags}))


@pytest.fixture()
def manifest_header():
    """manifest_header(scenario_file=None, policy="expert", **run_manifest fields): the first line
    that `eval sorting` with those flags writes to episodes.jsonl."""
    return _header
