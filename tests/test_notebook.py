"""Every notebook in notebooks/ runs top to bottom in its fast mode, and is committed without outputs.

The notebooks are found by a glob, so a new notebook is tested without a change here. Each one
asserts what must hold in its own cells; `CHECKS` adds checks on the outputs of a few.
"""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
# nbclient's per-cell limit: a fast-mode notebook that needs this long is a bug, not slowness.
CELL_TIMEOUT_S = 900


def _outputs(nb) -> list:
    return [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]


def _check_sorting_station(nb) -> None:
    text = "".join(o.get("text", "") for o in _outputs(nb))
    assert "sorted 1/1" in text  # the fast mode's one-object episode succeeded
    assert any(o.get("output_type") == "display_data" for o in _outputs(nb))  # the figures render


# Checks on a notebook's executed outputs, beyond "no cell raised", by file name.
CHECKS = {"sorting_station.ipynb": _check_sorting_station}


def test_the_notebooks_are_found():
    assert "sorting_station.ipynb" in [p.name for p in NOTEBOOKS]
    assert set(CHECKS) <= {p.name for p in NOTEBOOKS}


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path, monkeypatch, tmp_path):
    """Executes every cell in a fresh kernel (DIVLA_NOTEBOOK_FAST=1, working directory tmp_path);
    a cell that raises, including a failed assert, fails the test with the cell's traceback."""
    monkeypatch.setenv("DIVLA_NOTEBOOK_FAST", "1")  # the kernel inherits the environment
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3", allow_errors=False,
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    assert not [o for o in _outputs(nb) if o.get("output_type") == "error"]
    if path.name in CHECKS:
        CHECKS[path.name](nb)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_committed_without_outputs(path):
    """Outputs stay out of git (they are large, and stale the moment the code changes)."""
    nb = nbformat.read(path, as_version=4)
    dirty = [i for i, cell in enumerate(nb.cells) if cell.cell_type == "code"
             and (cell.get("outputs") or cell.get("execution_count") is not None)]
    assert not dirty, (f"{path.name}: code cells {dirty} have outputs or an execution count; clear "
                       "them (Jupyter: Edit > Clear All Outputs) before committing")
