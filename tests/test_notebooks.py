"""The analysis notebooks execute headless on a results folder and write their figures.

`run_notebook` is reusable: point it at any results folder (e.g. the output of a real tiny multirun).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from test_analysis import ablation_jobs, make_fake_multirun

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def _nbformat():
    """nbformat, imported when a test first needs it: its jsonschema import builds an RFC 3987 grammar (~4 s), and
    every pytest worker collects this module (test_multirun imports it too)."""
    return pytest.importorskip("nbformat")


def run_notebook(name: str, results: str | Path, figures: str | Path, timeout: int = 180):
    """Execute notebooks/<name> with BTRL_RESULTS / BTRL_FIGURES set, 200 bootstrap samples (kernel `python3`,
    cwd notebooks/)."""
    nbclient = pytest.importorskip("nbclient")
    nb = _nbformat().read(NOTEBOOKS / name, as_version=4)
    env = {"BTRL_RESULTS": str(results), "BTRL_FIGURES": str(figures), "BTRL_N_BOOT": "200"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the kernel process inherits them
    try:
        client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=timeout,
                                         resources={"metadata": {"path": str(NOTEBOOKS)}})
        client.execute()
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    return nb


@pytest.fixture(scope="module")
def fake_results(tmp_path_factory):
    root = tmp_path_factory.mktemp("results") / "multirun" / "2024-01-01" / "12-00-00"
    jobs = [{"objective": o, "task": t, "seed": s} for o in ("dreamer", "cvrl", "btrl")
            for t in ("cheetah_run", "walker_run") for s in (0, 1)]
    jobs += ablation_jobs("objective.proj_dim", [200, 1000]) + ablation_jobs("objective.weight", [0.001, 0.1])
    return make_fake_multirun(root, jobs)


def _png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:4] == b"\x89PNG"


def _has_image_output(nb) -> bool:
    return any("image/png" in out.get("data", {}) for cell in nb.cells for out in cell.get("outputs", []))


def test_notebooks_are_stored_without_outputs():
    for name in ("plot_returns.ipynb", "ablations.ipynb"):
        nbformat = _nbformat()
        nb = nbformat.read(NOTEBOOKS / name, as_version=4)
        nbformat.validate(nb)
        assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), name


def test_plot_returns_notebook(fake_results, tmp_path):
    # BTRL_RESULTS relative to the project root, as the README writes it; the kernel starts in notebooks/.
    relative = os.path.relpath(fake_results, NOTEBOOKS.parent)
    assert not (NOTEBOOKS / relative).exists()
    nb = run_notebook("plot_returns.ipynb", relative, tmp_path / "figs")
    for name in ("returns.png", "aggregate.png", "probability_of_improvement.png"):
        assert _png(tmp_path / "figs" / name), name
    assert _has_image_output(nb)
    table = nb.cells[-1]["outputs"][-1]["data"]["text/plain"]
    assert "cvrl" in table and "dreamer" in table and "estimate" in table


def test_ablations_notebook(fake_results, tmp_path):
    nb = run_notebook("ablations.ipynb", fake_results, tmp_path / "figs")
    written = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert written == ["ablation_objective_proj_dim.png", "ablation_objective_weight.png"]
    assert all(_png(tmp_path / "figs" / name) for name in written)
    assert _has_image_output(nb)
