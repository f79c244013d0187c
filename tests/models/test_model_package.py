"""Package rules: models/ is torch + numpy only (never pydrake); the bench runs."""

import ast
from pathlib import Path

from divla_drake import models
from divla_drake.bench.cli import BENCHMARKS
from divla_drake.bench.policy import bench_policy


def test_models_never_import_pydrake():
    root = Path(models.__file__).parent
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            assert not any(n.split(".")[0] == "pydrake" for n in names), f"{path.relative_to(root)}: {names}"


def test_policy_bench_smoke():
    assert "policy" in BENCHMARKS
    rows = bench_policy("tiny", queries=1, warmup=0, reasoning_tokens=2, progress=False)
    assert [r["mode"] for r in rows] == ["reasoning (2 tok)", "cached reasoning", "no reasoning"]
    assert rows[0]["reasoning_tokens"] == 2.0 and rows[2]["reasoning_tokens"] == 0.0
    assert all(r["median_ms"] > 0 and r["actions_per_s"] > 0 for r in rows)


def test_model_packages_depend_one_way():
    # common <- divla <- baselines; perception stands alone. Imports inside functions count.
    root = Path(models.__file__).parent
    allowed = {"common": {"common"}, "divla": {"common", "divla"}, "perception": {"perception"},
               "baselines": {"common", "divla", "baselines"}}
    for package, deps in allowed.items():
        for path in sorted((root / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if not isinstance(node, ast.ImportFrom):
                    continue
                if node.level:  # relative to models/<package>/
                    parts = [package][: max(0, 2 - node.level)] + (node.module or "").split(".")
                elif (node.module or "").startswith("divla_drake.models."):
                    parts = node.module.split(".")[2:]
                else:
                    assert not (node.module or "").startswith("divla_drake"), f"{path}: {node.module}"
                    continue
                assert parts[0] in deps, f"{path.relative_to(root)} imports models.{'.'.join(parts)}"
