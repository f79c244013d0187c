"""The notebook runs top to bottom (fast mode: a one-object episode)."""

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "sorting_station.ipynb"


@pytest.mark.slow
def test_sorting_notebook_runs(monkeypatch, tmp_path):
    monkeypatch.setenv("DIVLA_NOTEBOOK_FAST", "1")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "sorted 1/1" in outputs
    assert any(o.get("output_type") == "display_data" for c in nb.cells for o in c.get("outputs", []))
    assert os.environ["DIVLA_NOTEBOOK_FAST"] == "1"
