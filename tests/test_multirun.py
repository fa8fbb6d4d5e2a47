"""Tiny Hydra multiruns through the real CLI and the launchers, then the analysis on their output.

The joblib sweep runs once per module and feeds load_runs and both notebooks; the submitit-local sweep
(the code path of btrl_slurm) is an ablation-style sweep over a BTRL-only key, so the ablations notebook
draws a real figure from it. Runs are cut to 200 env steps (one evaluation, one checkpoint) from the
command line; experiment=smoke itself is left as it is.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from cli import cli_env, read_metrics, train
from test_notebooks import _has_image_output, _png, run_notebook

from btrl.analysis import ablation_keys, load_runs, runs_table

pytestmark = pytest.mark.slow

TINY = ("experiment=smoke", "trainer.steps=200", "callbacks.evaluate.every=200")


def multirun(sweep_dir: Path, launcher: str, *sweep: str) -> Path:
    """`btrl-train -m <TINY> <sweep> hydra/launcher=<launcher>` into `sweep_dir`, progress bars on; its stderr
    is kept in `sweep_dir/stderr.txt`."""
    env = cli_env()
    env.pop("BTRL_NO_PROGRESS")
    proc = train("-m", *TINY, *sweep, f"hydra/launcher={launcher}", f"hydra.sweep.dir={sweep_dir}", timeout=420,
                 env=env)
    (sweep_dir / "stderr.txt").write_text(proc.stderr)
    return sweep_dir


def job_dirs(sweep_dir: Path) -> list[Path]:
    return sorted((p for p in sweep_dir.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))


def check_complete_run(run_dir: Path) -> dict:
    """Everything one job must leave behind; returns its Hydra overrides as a dict."""
    metrics = read_metrics(run_dir)
    assert any("eval/return" in m for m in metrics), run_dir
    assert max(m["step"] for m in metrics) == 200
    assert (run_dir / "checkpoints" / "latest.pt").is_file()
    assert len(list((run_dir / "episodes").glob("*.npz"))) == 2  # 200 env steps / 100 per episode
    overrides = dict(o.split("=", 1) for o in yaml.safe_load((run_dir / ".hydra" / "overrides.yaml").read_text()))
    info = json.loads((run_dir / "run.json").read_text())
    assert info["objective"] == overrides.get("objective", "btrl") and info["seed"] == int(overrides["seed"])
    return overrides


@pytest.fixture(scope="module")
def joblib_sweep(tmp_path_factory) -> Path:
    return multirun(tmp_path_factory.mktemp("joblib") / "sweep", "joblib", "objective=btrl,cvrl", "seed=0,1")


@pytest.fixture(scope="module")
def submitit_sweep(tmp_path_factory) -> Path:
    return multirun(tmp_path_factory.mktemp("submitit") / "sweep", "btrl_local", "objective=btrl", "seed=0,1",
                    "objective.lambd=0.01,0.1")


def test_joblib_multirun_leaves_one_complete_run_per_job(joblib_sweep):
    assert (joblib_sweep / "multirun.yaml").is_file()
    jobs = job_dirs(joblib_sweep)
    assert [p.name for p in jobs] == ["0", "1", "2", "3"]
    pairs = {(o["objective"], o["seed"]) for o in map(check_complete_run, jobs)}
    assert pairs == {("btrl", "0"), ("btrl", "1"), ("cvrl", "0"), ("cvrl", "1")}


def test_joblib_jobs_label_their_progress_bars_and_log_their_progress(joblib_sweep):
    """Jobs that run at once share one terminal: each bar names its job; each job's train.log has its progress."""
    stderr = (joblib_sweep / "stderr.txt").read_text()
    for num, (objective, seed) in enumerate([("btrl", 0), ("btrl", 1), ("cvrl", 0), ("cvrl", 1)]):
        label = f"job {num}: {objective} cheetah_run s{seed}"
        assert f"{label}: env steps" in stderr, (label, stderr[-2000:])
        log = (joblib_sweep / str(num) / "train.log").read_text()
        assert f"{label}: env step 0 of 200: starting" in log and "env step 200/200 (100%)" in log


def test_load_runs_on_the_joblib_multirun(joblib_sweep):
    df = load_runs(joblib_sweep)
    runs = runs_table(df).sort_values(["objective", "seed"])
    assert len(runs) == 4
    assert list(runs["objective"]) == ["btrl", "btrl", "cvrl", "cvrl"] and list(runs["seed"]) == [0, 1, 0, 1]
    assert (runs["task"] == "cheetah_run").all() and (runs["background"] == "builtin").all()
    assert ablation_keys(df) == []  # objective and seed are the sweep's axes, not ablation columns
    assert df[df["tag"] == "eval/return"]["run"].nunique() == 4


def test_notebooks_on_the_joblib_multirun(joblib_sweep, tmp_path):
    figures = tmp_path / "figures"
    nb = run_notebook("plot_returns.ipynb", joblib_sweep, figures)
    assert _png(figures / "returns.png") and _png(figures / "aggregate.png") and _has_image_output(nb)
    run_notebook("ablations.ipynb", joblib_sweep, tmp_path / "none")  # no ablation key: runs, draws nothing
    assert not list((tmp_path / "none").glob("*.png"))


def test_submitit_local_multirun_leaves_one_complete_run_per_job(submitit_sweep):
    jobs = job_dirs(submitit_sweep)
    assert len(jobs) == 4 and (submitit_sweep / ".submitit").is_dir()
    values = {(o["seed"], float(o["objective.lambd"])) for o in map(check_complete_run, jobs)}
    assert values == {("0", 0.01), ("0", 0.1), ("1", 0.01), ("1", 0.1)}


def test_ablations_notebook_on_the_submitit_multirun(submitit_sweep, tmp_path):
    df = load_runs(submitit_sweep)
    assert ablation_keys(df) == ["objective.lambd"]
    assert sorted(runs_table(df)["objective.lambd"]) == [0.01, 0.01, 0.1, 0.1]
    nb = run_notebook("ablations.ipynb", submitit_sweep, tmp_path)
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["ablation_objective_lambd.png"]
    assert _png(tmp_path / "ablation_objective_lambd.png") and _has_image_output(nb)
