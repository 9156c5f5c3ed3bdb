"""Every notebook in notebooks/ runs top to bottom (nbclient, a fresh kernel): at the
small size PARTICLEJAX_SMALL=1 asks for, within a minute, in the suite; at the size
a reader gets (marked `fullsize`, run by .ci/run after the suite). Each is committed
with the outputs of a full-size run, so a reader sees the figures without running
it: `python tests/test_notebooks.py` runs them all at full size and writes the
outputs in place."""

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
def test_notebook_is_committed_with_full_size_outputs(path):
    nb = nbformat.read(path, as_version=4)
    assert nb.metadata.get("particlejax", {}).get("size") == "full", (
        f"{path.name}: not the outputs of a full-size run; run "
        "`python tests/test_notebooks.py` and commit the notebooks"
    )
    count = 0
    for k, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        count += 1
        assert cell.execution_count == count, f"{path.name}: cell {k} run out of order"
        for out in cell.outputs:
            assert out.output_type != "error", f"{path.name}: cell {k} failed"


def execute(path, size: str, cwd) -> nbformat.NotebookNode:
    """Run a notebook top to bottom in a fresh kernel at `size` ("small" or
    "full"); raises CellExecutionError naming the cell on any error."""
    nb = nbformat.read(path, as_version=4)
    env = dict(os.environ, MPLBACKEND="Agg")
    env.pop("PARTICLEJAX_SMALL", None)
    if size == "small":
        env["PARTICLEJAX_SMALL"] = "1"
    client = nbclient.NotebookClient(
        nb,
        timeout=None if size == "full" else 2 * LIMIT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(cwd)}},  # files land in cwd
    )
    client.execute(env=env)
    nb.metadata["particlejax"] = {"size": size}
    return nb


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path):
    start = time.perf_counter()
    execute(path, "small", tmp_path)
    elapsed = time.perf_counter() - start
    limit = limit_s()
    assert elapsed < limit, f"{path.name} took {elapsed:.0f} s (limit {limit:.0f} s)"


@pytest.mark.fullsize
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_at_full_size(path, tmp_path):
    execute(path, "full", tmp_path)


if __name__ == "__main__":  # run every notebook at full size, outputs in place
    import sys
    import tempfile

    chosen = [p for p in NOTEBOOKS if not sys.argv[1:] or p.stem in sys.argv[1:]]
    for path in chosen:
        start = time.perf_counter()
        with tempfile.TemporaryDirectory() as cwd:
            nb = execute(path, "full", cwd)
        nbformat.write(nb, path)
        print(f"{path.name}: {time.perf_counter() - start:.0f} s", flush=True)
