"""docs/tutorial.ipynb runs top to bottom, so the tutorial cannot go stale."""

import os

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_tutorial_runs_and_its_probe_beats_the_mean_action():
    nb = nbformat.read(os.path.join(ROOT, "docs", "tutorial.ipynb"), as_version=4)
    assert all(not cell.get("outputs") for cell in nb.cells if cell.cell_type == "code"), "commit the notebook without outputs"
    NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": os.path.join(ROOT, "docs")}}
    ).execute()
    text = "".join(out.get("text", "") for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs)
    assert "untrained loss" in text and "held-out action MSE" in text
    line = next(line for line in text.splitlines() if line.startswith("held-out action MSE"))
    probe, mean_action = (float(part.split()[-1]) for part in line.split(":")[1].split(","))
    assert probe < mean_action, line  # a few dozen pre-training steps already give a representation a head can use
