"""The tasks of the paper's experiments, each a scene, an expert and a success rule.

`TASKS` maps a task name to the module that defines it; each such module has a `TASK`
(`divla_drake.tasks.base.Task`). Modules are imported on first use, so listing the tasks costs
nothing and a task's heavy imports stay out of the others' runs.
"""

from __future__ import annotations

import importlib

from divla_drake.errors import ScenarioError, nearest

TASKS: dict[str, str] = {
    "sorting": "divla_drake.tasks.sorting",
    "bin_picking": "divla_drake.tasks.bin_picking",
    "multitask": "divla_drake.tasks.multitask",
    "novel_instructions": "divla_drake.tasks.novel_instructions",
    "bussing": "divla_drake.tasks.bussing",
}


class UnknownTaskError(ScenarioError):
    """A task name that is not in TASKS."""


def get_task(name: str):
    """Returns the `Task` of `name`; an unknown name suggests the nearest."""
    if name not in TASKS:
        raise UnknownTaskError(f"unknown task {name!r}{nearest(name, TASKS)}; tasks: {', '.join(TASKS)}")
    return importlib.import_module(TASKS[name]).TASK
