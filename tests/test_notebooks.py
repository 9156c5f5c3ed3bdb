"""Every notebook in notebooks/ runs top to bottom (nbclient, a fresh kernel) at the
small size PARTICLEJAX_SMALL=1 asks for, within a minute, and is committed without
outputs, so no stale output can disagree with the code."""

import os
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
LIMIT_S = 60


def limit_s() -> float:
    """A minute on a machine to itself; more, in proportion, when other work
    already keeps every core busy (compilation is CPU-bound)."""
    try:
        busy = os.getloadavg()[0] / (os.cpu_count() or 1)
    except OSError:  # no load average on this platform
        busy = 1.0
    return LIMIT_S * max(1.0, busy)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_is_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    for k, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert not cell.outputs, f"{path.name}: cell {k} has stale outputs"
            assert cell.execution_count is None, f"{path.name}: cell {k} was run"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("PARTICLEJAX_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=2 * LIMIT_S,  # per cell; the whole notebook is timed below
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},  # files land in tmp
    )
    start = time.perf_counter()
    client.execute()  # raises CellExecutionError naming the cell on any error
    elapsed = time.perf_counter() - start
    limit = limit_s()
    assert elapsed < limit, f"{path.name} took {elapsed:.0f} s (limit {limit:.0f} s)"
