"""Every notebook in notebooks/ executes without error, with the small-sample setting (BAYESCAL_NB_FAST=1); three
of them with the slow tests (:data:`SLOW_NOTEBOOKS`).

The notebooks run in memory through nbclient (what nbmake and ``jupyter nbconvert --execute`` use); the
committed files and their outputs are left as they are (``make notebooks`` refreshes those).
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
EXPECTED = ["01_quickstart", "02_paper_reproduced", "03_uncertainty", "04_capture", "05_heading"]
TIMEOUT_S = 170  # per cell; the whole fast run must stay under 3 minutes on a 2-core machine


def notebooks():
    return sorted(NOTEBOOKS.glob("*.ipynb"))


def test_the_notebooks_are_there():
    names = [p.stem for p in notebooks()]
    missing = [n for n in EXPECTED if n not in names]
    assert not missing, f"missing notebooks: {', '.join(missing)}"


def test_notebooks_are_committed_with_outputs():
    """They must read well on GitHub: every code cell that ran has its execution count, and some show figures."""
    for path in notebooks():
        nb = nbformat.read(path, as_version=4)
        code = [c for c in nb.cells if c.cell_type == "code" and c.source.strip()]
        assert code, f"{path.name} has no code"
        assert all(c.get("execution_count") for c in code), f"{path.name} was saved without running every cell"
        images = sum("image/png" in o.get("data", {}) for c in code for o in c.get("outputs", []))
        assert images >= 1, f"{path.name} shows no figure"
        errors = [o for c in code for o in c.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors, f"{path.name} was saved with an error: {errors[0].get('ename')}"


# The notebooks of statistics over many sampled fits and sessions, and the real-time capture, run with the slow tests
# (make test-slow; CI runs both): 20.8 + 35.2 + 34.1 s of one worker in the fast suite's run of 2026-12-25, which took a
# fresh clone's `make test` past the 10-minute line (611.8 s). The quickstart and the heading stay in `make test`.
SLOW_NOTEBOOKS = {"02_paper_reproduced", "03_uncertainty", "04_capture"}


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.stem in SLOW_NOTEBOOKS else p
                                  for p in notebooks()], ids=lambda p: p.stem)
def test_notebook_runs(path, monkeypatch, tmp_path):
    monkeypatch.setenv("BAYESCAL_NB_FAST", "1")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    start = time.perf_counter()
    client.execute()  # raises CellExecutionError naming the cell on any error
    took = time.perf_counter() - start
    assert took < 180, f"{path.name} took {took:.0f} s under BAYESCAL_NB_FAST=1"
    print(f"{path.name}: {took:.1f} s")
