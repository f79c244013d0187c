"""The direction of dependency between the project's layers, read from the code with `ast`.

    models  <-  systems  <-  run time (episode, eval, station, policies, perception, ...)
    perception  <-  data  <-  training  <-  the trainer CLIs (train, privileged, collect, ...)

Every import counts, those inside functions too: an import that is only deferred still makes
the importing module depend on the imported one. Each rule lists its offenders as
`path:line  module -> imported module`. In the spirit of tests/models/test_model_package.py
("no pydrake in models"); nothing is imported or run here.
"""

from __future__ import annotations

import ast
import importlib.util
from collections import deque
from functools import lru_cache
from pathlib import Path

import pytest

# Trainer CLIs: `python -m divla_drake.X` that train or record training data.
TRAINER_CLIS = ("divla_drake.train", "divla_drake.privileged", "divla_drake.localizer",
                "divla_drake.pretrain_vision", "divla_drake.collect", "divla_drake.openloop",
                "divla_drake.encoder", "divla_drake.train_pixel")
CLIS = TRAINER_CLIS + ("divla_drake.eval",)
TRAINING = ("divla_drake.training",)
DATA = ("divla_drake.data",)
MODELS = ("divla_drake.models",)
SYSTEMS = ("divla_drake.systems",)
PERCEPTION = ("divla_drake.perception",)
RUN_TIME = ("divla_drake.episode", "divla_drake.eval", "divla_drake.station", "divla_drake.serve",
            "divla_drake.gym", "divla_drake.follow", "divla_drake.vqa", "divla_drake.intervention",
            "divla_drake.policies", "divla_drake.perception", "divla_drake.systems")


def within(module: str, prefixes) -> bool:
    """Whether `module` is one of `prefixes` or a submodule of one."""
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def package_dir(name: str) -> Path:
    """Where an installed package lives on disk (systems/ and models/ sit at the top level)."""
    spec = importlib.util.find_spec(name)
    (location,) = spec.submodule_search_locations
    return Path(location)


@lru_cache(maxsize=1)
def project_modules() -> dict[str, Path]:
    """Every module of the project: dotted name -> file."""
    files = {}
    for package in ("divla_drake", "divla_drake.systems", "divla_drake.models"):
        root = package_dir(package)
        for path in sorted(root.rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            if "checkpoints" in parts or "__pycache__" in parts:
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            files.setdefault(".".join((package, *parts)), path)
    return files


def resolve(name: str, files) -> str | None:
    """The project module an imported dotted name refers to (its longest module prefix)."""
    while name:
        if name in files:
            return name
        name = name.rpartition(".")[0]
    return None


@lru_cache(maxsize=1)
def import_edges() -> list[tuple[str, str, str, int]]:
    """(importing module, imported name, project module it resolves to or "", line) for every
    import statement anywhere in the project, resolving relative imports."""
    files = project_modules()
    edges = []
    for module, path in files.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package
                    for _ in range(node.level - 1):
                        anchor = anchor.rpartition(".")[0]
                    base = anchor + ("." + base if base else "")
                # `from pkg import mod` imports the module pkg.mod; `from mod import name` imports mod.
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            else:
                continue
            for name in dict.fromkeys(names):
                target = resolve(name, files) or ""
                if target != module:
                    edges.append((module, name, target, node.lineno))
    return edges


def offenders(importers, forbidden) -> list[str]:
    """`path:line  module -> imported` for each import by an `importers` module that `forbidden`
    (a predicate on (imported name, project module or "")) rejects."""
    files = project_modules()
    lines = []
    for module, name, target, line in import_edges():
        if within(module, importers) and forbidden(name, target):
            path = files[module]
            lines.append(f"{path.parent.name}/{path.name}:{line}  {module} -> {target or name}")
    return sorted(set(lines))


def check(rule: str, lines: list[str]) -> None:
    if lines:
        pytest.fail(f"{rule}; {len(lines)} offending import(s):\n" + "\n".join(lines), pytrace=False)


def test_the_project_is_found():
    files = project_modules()
    for module in ("divla_drake.episode", "divla_drake.systems.scripted_expert", "divla_drake.models.divla.policy",
                   "divla_drake.training", "divla_drake.data", "divla_drake.perception"):
        assert module in files, f"{module} not found among {len(files)} modules"
    assert any(within(m, SYSTEMS) and t == "divla_drake.systems.policy_system"
               for m, _, t, _ in import_edges()), "the import scan finds nothing"


def test_models_import_only_models_and_never_pydrake():
    check("divla_drake.models must stay pure torch/numpy: no pydrake, nothing of divla_drake outside "
          "divla_drake.models",
          offenders(MODELS, lambda name, target: name.split(".")[0] == "pydrake"
                    or (name.split(".")[0] == "divla_drake" and not within(target or name, MODELS))))


def test_systems_import_only_systems_and_models():
    check("divla_drake.systems may import only divla_drake.systems and divla_drake.models (not the app "
          "layer: robots, tasks, scenario, station, episode, eval, training, CLIs)",
          offenders(SYSTEMS, lambda name, target: name.split(".")[0] == "divla_drake"
                    and not within(target or name, SYSTEMS + MODELS)))


@pytest.mark.parametrize("importers, forbidden, rule", [
    (RUN_TIME, TRAINING + TRAINER_CLIS,
     "run-time modules (episode, eval, station, serve, follow, vqa, intervention, policies, perception, "
     "systems) must not import training modules or trainer CLIs"),
    (TRAINING, CLIS, "divla_drake.training must not import a CLI module"),
    (DATA, TRAINING + CLIS, "divla_drake.data must not import training or CLI modules"),
    (PERCEPTION, DATA + TRAINING + CLIS, "divla_drake.perception must not import data, training or CLI modules"),
], ids=["run-time", "training", "data", "perception"])
def test_dependencies_run_one_way(importers, forbidden, rule):
    check(rule, offenders(importers, lambda name, target: within(target, forbidden)))


def test_run_time_reaches_no_training_module_through_any_chain_of_imports():
    """What evaluating a policy may load: no import path from a run-time module ends in training."""
    graph = {}
    for module, _, target, _ in import_edges():
        if target:
            graph.setdefault(module, set()).add(target)
    chains = []
    for start in sorted(m for m in project_modules() if within(m, RUN_TIME)):
        previous, queue = {start: None}, deque([start])
        while queue:
            module = queue.popleft()
            for target in sorted(graph.get(module, ())):
                if target not in previous:
                    previous[target] = module
                    if not within(target, TRAINING + TRAINER_CLIS):  # report the first one reached
                        queue.append(target)
        for reached in sorted(m for m in previous if within(m, TRAINING + TRAINER_CLIS)):
            chain = [reached]
            while previous[chain[-1]] is not None:
                chain.append(previous[chain[-1]])
            chains.append(" -> ".join(reversed(chain)))
    check("no run-time module (episode, eval, station, serve, follow, vqa, intervention, policies, "
          "perception, systems) may reach a training module or trainer CLI through its imports", chains)
