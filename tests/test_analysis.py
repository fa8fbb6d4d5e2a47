"""btrl.analysis: loading run directories, statistics over seeds, figures and the btrl-plot CLI.

`write_run` / `make_fake_multirun` / `ablation_jobs` build run directories in the trainer's layout
(run.json, .hydra/, metrics.jsonl; multirun.yaml on top) and are reused by test_notebooks.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml

from btrl.analysis import (
    ablation_keys,
    ablation_runs,
    aggregate,
    bootstrap_mean_band,
    eval_returns,
    final_returns,
    find_results,
    iqm,
    load_reference,
    load_runs,
    mean_and_band,
    plot_ablation,
    plot_aggregate,
    plot_returns,
    figures_dir,
    improvement_probabilities,
    probability_of_improvement,
    read_metrics,
    runs_table,
    save_all,
    stratified_bootstrap_ci,
)
from btrl.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
SKILL = {"dreamer": 200.0, "cvrl": 600.0, "btrl": 450.0}  # fake final returns per objective


# --------------------------------------------------------------------------------- fake run directories
def _set(config: dict, dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    for part in parents:
        config = config.setdefault(part, {})
    config[leaf] = value


def write_run(run_dir: str | Path, objective: str = "btrl", task: str = "cheetah_run",
              background: str = "builtin", seed: int = 0, overrides: dict[str, Any] | None = None,
              steps: Sequence[int] = tuple(range(5000, 50001, 5000)), eval_every: int = 2,
              run_json: bool = True, final: float | None = None) -> Path:
    """Write one run directory like the trainer does; eval/return rises linearly to `final` (± seed noise)."""
    run_dir = Path(run_dir)
    (run_dir / ".hydra").mkdir(parents=True, exist_ok=True)
    overrides = dict(overrides or {})
    config: dict[str, Any] = {"seed": seed, "task": {"name": task}, "background": {"name": background},
                              "objective": {"name": objective}, "trainer": {"steps": max(steps)}}
    if objective == "btrl":
        config["objective"].update(proj_dim=200, weight=0.001, lambd=0.01)
    for key, value in overrides.items():
        _set(config, key, value)
    override_list = [f"objective={objective}", f"task={task}", f"seed={seed}"]
    override_list += [f"{k}={v}" for k, v in overrides.items()]
    (run_dir / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    (run_dir / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(override_list))
    hydra = {"hydra": {"runtime": {"choices": {"objective": objective, "task": task, "background": background}},
                       "overrides": {"task": override_list}}}
    (run_dir / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump(hydra))
    if run_json:
        info = {"objective": objective, "task": task, "background": background, "seed": seed}
        (run_dir / "run.json").write_text(json.dumps(info))
    final = SKILL.get(objective, 300.0) if final is None else final
    rng = np.random.default_rng(seed + 100 * len(task))
    with open(run_dir / "metrics.jsonl", "w") as f:
        for i, step in enumerate(steps):
            record = {"step": int(step), "time": 0.5 * i, "train/return": final * step / max(steps) * 0.8,
                      "loss/model": 10.0 / (i + 1), "env/fps": 100.0}
            if (i + 1) % eval_every == 0:
                record["eval/return"] = final * step / max(steps) + rng.normal(0, 20)
                record["eval/return_std"] = 15.0
            f.write(json.dumps(record) + "\n")
    return run_dir


def make_fake_multirun(root: str | Path, jobs: Iterable[dict[str, Any]] | None = None, **run_kwargs) -> Path:
    """Hydra multirun layout: `root/multirun.yaml` and job folders 0, 1, ...; one run per job dict.

    A job dict has objective / task / background / seed and any dotted override keys (e.g.
    `objective.proj_dim`). Default jobs: dreamer, cvrl, btrl × cheetah_run, walker_run × seeds 0, 1, 2.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if jobs is None:
        jobs = [{"objective": o, "task": t, "seed": s} for o in ("dreamer", "cvrl", "btrl")
                for t in ("cheetah_run", "walker_run") for s in range(3)]
    jobs = list(jobs)
    (root / "multirun.yaml").write_text(yaml.safe_dump({"hydra": {"mode": "MULTIRUN"}}))
    for i, job in enumerate(jobs):
        job = dict(job)
        base = {k: job.pop(k) for k in ("objective", "task", "background", "seed") if k in job}
        write_run(root / str(i), overrides=job, **base, **run_kwargs)
    return root


def ablation_jobs(key: str, values: Sequence[Any], seeds: Sequence[int] = (0, 1),
                  objective: str = "btrl", task: str = "cheetah_run") -> list[dict[str, Any]]:
    """Jobs of a one-key sweep (e.g. `objective.proj_dim` over 200, 1000) for `make_fake_multirun`."""
    return [{"objective": objective, "task": task, "seed": s, key: v} for v in values for s in seeds]


# ----------------------------------------------------------------------------------------------- loading
def test_single_run(tmp_path):
    run = write_run(tmp_path / "run", seed=3)
    df = load_runs(run)
    assert list(df.columns[:6]) == ["run", "objective", "task", "background", "seed", "overrides"]
    assert list(df.columns[-4:]) == ["step", "time", "tag", "value"]
    assert set(df["tag"]) == {"train/return", "loss/model", "env/fps", "eval/return", "eval/return_std"}
    assert (df["objective"] == "btrl").all() and (df["seed"] == 3).all() and (df["run"] == str(run)).all()
    assert df["overrides"].iat[0] == "objective=btrl,task=cheetah_run,seed=3"
    returns = eval_returns(df)
    assert list(returns["step"]) == list(range(10000, 50001, 10000))
    assert "return" in returns.columns and "tag" not in returns.columns


def test_multirun_folder_with_override_columns(tmp_path):
    root = make_fake_multirun(tmp_path / "sweep", jobs=ablation_jobs("objective.proj_dim", [200, 1000])
                              + [{"objective": "dreamer", "task": "cheetah_run", "seed": 0}])
    df = load_runs(root)
    runs = runs_table(df)
    assert [Path(r).name for r in runs["run"]] == ["0", "1", "2", "3", "4"]
    assert "objective.proj_dim" in df.columns and "objective" in df.columns
    assert df["objective.proj_dim"].dtype.kind in "if"
    assert list(runs["objective.proj_dim"].iloc[:4]) == [200, 200, 1000, 1000]
    assert np.isnan(runs["objective.proj_dim"].iat[4])  # dreamer has no projector
    assert ablation_keys(df) == ["objective.proj_dim"]
    assert (runs["last_step"] == 50000).all()


def test_ablation_runs_hold_other_swept_keys_at_their_common_value(tmp_path):
    jobs = ablation_jobs("objective.proj_dim", [200, 1000]) + ablation_jobs("objective.weight", [0.1])
    jobs += [{"objective": "dreamer", "seed": 0}]
    df = load_runs(make_fake_multirun(tmp_path / "m", jobs))
    assert ablation_keys(df) == ["objective.proj_dim", "objective.weight"]
    runs = runs_table(ablation_runs(df, "objective.proj_dim"))
    # The weight=0.1 runs (proj_dim 200 from their config) and dreamer (no projector) are left out.
    assert list(runs["objective.proj_dim"]) == [200, 200, 1000, 1000]
    assert (runs["objective.weight"] == 0.001).all()
    assert ablation_runs(df, "objective.proj_dim", others="pool")["run"].nunique() == 6
    with pytest.raises(ConfigError, match="no override"):
        ablation_runs(df, "objective.nope")


def test_override_missing_in_some_runs_is_read_from_their_config(tmp_path):
    write_run(tmp_path / "a", seed=0, overrides={"objective.weight": 0.1})
    write_run(tmp_path / "b", seed=1)  # default weight 0.001 only in its config.yaml
    runs = runs_table(load_runs(tmp_path))
    assert list(runs["objective.weight"]) == [0.1, 0.001]


def test_parent_of_several_folders_and_lists(tmp_path):
    make_fake_multirun(tmp_path / "results" / "sweep_a", jobs=[{"objective": "btrl", "seed": 0}])
    make_fake_multirun(tmp_path / "results" / "sweep_b", jobs=[{"objective": "cvrl", "seed": 0},
                                                               {"objective": "cvrl", "seed": 1}])
    write_run(tmp_path / "results" / "single")
    assert load_runs(tmp_path / "results")["run"].nunique() == 4
    listed = load_runs([tmp_path / "results" / "sweep_a", tmp_path / "results" / "sweep_b",
                        tmp_path / "results" / "sweep_a"])  # duplicates are loaded once
    assert listed["run"].nunique() == 3
    assert set(listed["objective"]) == {"btrl", "cvrl"}


def test_crashed_run_with_truncated_last_line(tmp_path):
    run = write_run(tmp_path / "run")
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 55000, "time": 9.0, "train/ret')
    with pytest.warns(UserWarning, match="skipped 1 unreadable line"):
        df = load_runs(run)
    assert df["step"].max() == 50000
    assert len(eval_returns(df)) == 5


def test_resumed_run_keeps_last_occurrence(tmp_path):
    run = write_run(tmp_path / "run", steps=[1000, 2000, 3000], eval_every=1)
    with open(run / "metrics.jsonl", "a") as f:  # resumed from the checkpoint at step 2000
        repeated = [(3000, 777.0), (4000, 888.0)]
        f.writelines(json.dumps({"step": step, "time": 5.0, "eval/return": value}) + "\n" for step, value in repeated)
    df = load_runs(run)
    assert not df.duplicated(["run", "step", "tag"]).any()
    returns = eval_returns(df).set_index("step")["return"]
    assert list(returns.index) == [1000, 2000, 3000, 4000]
    assert returns[3000] == 777.0 and returns[4000] == 888.0
    # Tags logged only before the resume keep their value at the repeated step.
    assert ((df["tag"] == "loss/model") & (df["step"] == 3000)).sum() == 1


def test_missing_run_json_falls_back_to_hydra(tmp_path):
    run = write_run(tmp_path / "old", objective="cvrl", task="walker_run", background="davis", seed=4,
                    run_json=False)
    df = load_runs(run)
    row = df.iloc[0]
    assert (row["objective"], row["task"], row["background"], row["seed"]) == ("cvrl", "walker_run", "davis", 4)
    (run / ".hydra" / "hydra.yaml").unlink()
    row = load_runs(run).iloc[0]  # the overrides still name objective and task
    assert (row["objective"], row["task"], row["background"]) == ("cvrl", "walker_run", "unknown")


def test_no_runs_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="no runs"):
        load_runs(tmp_path)
    with pytest.raises(ConfigError, match="no such file"):
        load_runs(tmp_path / "missing")


def test_read_metrics_ignores_non_numeric_values(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1, "time": 0.1, "a": 1.5, "b": "text", "c": null, "d": true}\n\n'
                    '[1, 2]\n{"step": 2, "a": NaN}\n')
    with pytest.warns(UserWarning, match="line 3"):
        df = read_metrics(path)
    assert list(df["tag"]) == ["a", "a"] and np.isnan(df["value"].iat[1]) and np.isnan(df["time"].iat[1])


def test_find_results_picks_newest_multirun(tmp_path):
    repo = tmp_path / "repo"
    old = make_fake_multirun(repo / "multirun" / "2024-01-01" / "10-00-00", jobs=[{"seed": 0}])
    new = make_fake_multirun(repo / "multirun" / "2024-01-02" / "09-00-00", jobs=[{"seed": 1}])
    os.utime(old / "multirun.yaml", (1e9, 1e9))
    (repo / "notebooks").mkdir()
    assert find_results(start=repo / "notebooks") == new
    (tmp_path / "elsewhere").mkdir()
    with pytest.raises(ConfigError, match="BTRL_RESULTS"):
        find_results(start=tmp_path / "elsewhere")


def test_relative_results_are_found_from_notebooks_too(tmp_path):
    """BTRL_RESULTS=multirun/... is written from the project root; the Jupyter kernel starts in notebooks/."""
    repo = tmp_path / "repo"
    sweep = make_fake_multirun(repo / "multirun" / "2024-01-01" / "10-00-00", jobs=[{"seed": 0}])
    (repo / "setup.cfg").write_text("[metadata]\n")
    (repo / "notebooks").mkdir()
    relative = "multirun/2024-01-01/10-00-00"
    assert find_results(relative, start=repo / "notebooks") == sweep
    assert find_results(relative, start=repo) == sweep
    with pytest.raises(ConfigError) as info:
        find_results("multirun/nope", start=repo / "notebooks")
    message = str(info.value)
    assert f"tried {repo / 'notebooks' / 'multirun/nope'}, {repo / 'multirun/nope'}" in message
    assert figures_dir("figs", start=repo / "notebooks") == repo / "figs"  # not notebooks/figs


# --------------------------------------------------------------------------------------------- statistics
def test_iqm_of_known_arrays():
    assert iqm(np.arange(8)) == pytest.approx(3.5)  # mean of 2, 3, 4, 5
    assert iqm([1.0, 2.0, 3.0, 100.0]) == pytest.approx(2.5)
    assert iqm(np.array([[0, 1, 2, 3], [4, 4, 4, 40]]), axis=1) == pytest.approx([1.5, 4.0])
    scipy_stats = pytest.importorskip("scipy.stats")
    x = np.random.default_rng(0).normal(size=37)
    assert iqm(x) == pytest.approx(scipy_stats.trim_mean(x, 0.25))


def test_bootstrap_band_contains_mean_and_shrinks_with_more_seeds():
    rng = np.random.default_rng(0)
    few, many = rng.normal(100, 30, size=(3, 20)), rng.normal(100, 30, size=(30, 20))
    widths = []
    for values in (few, many):
        mean, low, high, _ = bootstrap_mean_band(values, seed=0)
        assert np.allclose(mean, values.mean(axis=0))
        assert (low <= mean).all() and (mean <= high).all()
        widths.append((high - low).mean())
    assert widths[1] < 0.5 * widths[0]
    again = bootstrap_mean_band(few, seed=0)
    assert np.array_equal(again[1], bootstrap_mean_band(few, seed=0)[1])


def test_bootstrap_band_with_runs_of_different_lengths():
    values = np.array([[1.0, 2.0, 3.0], [3.0, 4.0, np.nan]])
    mean, low, high, n = bootstrap_mean_band(values)
    assert list(n) == [2, 2, 1] and np.allclose(mean, [2, 3, 3])
    assert low[2] == high[2] == 3.0 and low[0] >= 1.0 and high[0] <= 3.0


def test_mean_and_band_aligns_runs_on_a_common_grid(tmp_path):
    write_run(tmp_path / "a", seed=0, steps=[1000, 2000, 3000, 4000], eval_every=1, final=100)
    write_run(tmp_path / "b", seed=1, steps=[1500, 2500], eval_every=1, final=100)  # crashed early
    curves = mean_and_band(load_runs(tmp_path))
    assert list(curves["step"]) == [1000, 1500, 2000, 2500, 3000, 4000]
    assert list(curves["n"]) == [1, 2, 2, 2, 1, 1]


def test_stratified_bootstrap_ci():
    scores = {"a": [0.1, 0.2, 0.3, 0.4], "b": [0.5, 0.6, 0.7], "c": [0.9, 0.95]}
    point, low, high = stratified_bootstrap_ci(scores, "iqm", seed=1)
    assert point == pytest.approx(iqm(np.concatenate(list(scores.values()))))
    assert low <= point <= high and high - low > 0
    assert (point, low, high) == stratified_bootstrap_ci(scores, "iqm", seed=1)
    assert stratified_bootstrap_ci({"a": [0.5, 0.5]}, "mean") == pytest.approx((0.5, 0.5, 0.5))


TODAYS_SCORES = {"cheetah_run": [0.6251, 0.8972, 0.7757, 0.2252, 0.3002], "walker_run": [0.8736, 0.0053, 0.8212],
                 "cup_catch": [0.7971, 0.4679, 0.303, 0.2784]}


@pytest.mark.parametrize("metric, expected", [
    # btrl's hand-written IQM / mean / median before they became rliable's (commit 'btrl.analysis through rliable')
    ("iqm", (0.5448333333333333, 0.30885, 0.7729287499999997)),
    ("mean", (0.530825, 0.36606041666666667, 0.6867058333333332)),
    ("median", (0.5465, 0.2893, 0.7971)),
])
def test_rliable_metrics_give_todays_numbers(metric, expected):
    from rliable import metrics

    assert stratified_bootstrap_ci(TODAYS_SCORES, metric, n_boot=2000, seed=0) == pytest.approx(expected, rel=1e-12)
    pooled = np.concatenate(list(TODAYS_SCORES.values()))
    assert iqm(pooled) == pytest.approx(metrics.aggregate_iqm(pooled[None, :]))


def test_probability_of_improvement_by_hand_and_by_rliable():
    from rliable import metrics

    x, y = {"a": [1.0, 2.0, 3.0], "b": [5.0, 6.0]}, {"a": [0.0, 2.5], "b": [5.0, 7.0, 8.0]}
    # a: 4 of 6 pairs won; b: one won (6 > 5) and one tie (5 = 5) of 6 -> (4/6 + 1.5/6) / 2
    point, low, high = probability_of_improvement(x, y, n_boot=2000)
    assert point == pytest.approx((4 / 6 + 1.5 / 6) / 2) and low <= point <= high
    assert point == pytest.approx(np.mean([metrics.probability_of_improvement(np.array(x[t])[:, None],
                                                                               np.array(y[t])[:, None])
                                           for t in "ab"]))
    flip, *_ = probability_of_improvement(y, x, n_boot=10)
    assert flip == pytest.approx(1 - point)
    # Clearly separated runs: the interval excludes 0.5.
    p, lo, hi = probability_of_improvement({"t": [9, 10, 11, 12]}, {"t": [1, 2, 3, 4]}, n_boot=500)
    assert p == 1.0 and lo > 0.5
    # The numpy statistic inside rliable's bootstrap equals rliable's own, ties included (small integers tie often).
    from btrl.analysis.stats import _pairwise_improvement

    rng = np.random.default_rng(0)
    for shape_x, shape_y in (((3, 2), (4, 2)), ((5, 1), (5, 1)), ((2, 4), (6, 4))):
        a, b = rng.integers(0, 4, size=shape_x).astype(float), rng.integers(0, 4, size=shape_y).astype(float)
        assert _pairwise_improvement(a, b) == pytest.approx(metrics.probability_of_improvement(a, b))


def test_improvement_table_of_a_multirun(tmp_path):
    df = load_runs(make_fake_multirun(tmp_path / "m"))  # cvrl 600 > btrl 450 > dreamer 200, 2 tasks × 3 seeds
    table = improvement_probabilities(df, n_boot=200).set_index(["x", "y"])
    assert len(table) == 6 and (table["tasks"] == 2).all()
    assert table.loc[("cvrl", "dreamer"), "estimate"] == 1.0 and table.loc[("dreamer", "btrl"), "estimate"] == 0.0


def test_aggregate_normalises_final_returns(tmp_path):
    for seed in range(3):
        write_run(tmp_path / f"b{seed}", objective="btrl", seed=seed, steps=[1000, 2000], eval_every=1)
        write_run(tmp_path / f"d{seed}", objective="dreamer", seed=seed, steps=[1000, 2000], eval_every=1)
    df = load_runs(tmp_path)
    final = final_returns(df)
    assert len(final) == 6 and (final["step"] == 2000).all()
    assert final_returns(df, max_step=1000)["step"].max() == 1000
    table = aggregate(df, metrics=("mean",)).set_index("objective")
    expected = final[final["objective"] == "btrl"]["return"].mean() / 1000
    assert table.loc["btrl", "estimate"] == pytest.approx(expected)
    assert table.loc["btrl", "estimate"] > table.loc["dreamer", "estimate"]
    assert (table["runs"] == 3).all() and (table["tasks"] == 1).all()


def test_reference_table():
    ref = load_reference(task="cheetah_run")
    assert set(ref.columns) == {"background", "task", "method", "seed", "env_step", "eval_return", "source"}
    assert {"DreamerPro", "Dreamer v1"} <= set(ref["method"])
    assert set(load_reference(background="clean")["method"]) == {"Dreamer v1"}
    assert "clean" not in set(load_reference(background="natural")["background"])


# ------------------------------------------------------------------------------------------------- plots
def _is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plots_and_save_all(tmp_path):
    jobs = [{"objective": o, "task": t, "seed": s} for o in ("dreamer", "btrl")
            for t in ("cheetah_run", "walker_run") for s in (0, 1)]
    root = make_fake_multirun(tmp_path / "sweep", jobs + ablation_jobs("objective.lambd", [0.01, 0.1]))
    df = load_runs(root)
    fig = plot_returns(df, reference=True, n_boot=200, lines={"goal": 300.0})
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in axes] == ["cheetah_run\n(builtin background)", "walker_run\n(builtin background)"]
    labels = [line.get_label() for line in axes[0].get_lines()]
    # The lambd=0.1 runs are another configuration: their own curve, not pooled into btrl's.
    assert labels[:3] == ["btrl [objective.lambd=0.01]", "btrl [objective.lambd=0.1]", "dreamer"]
    assert any("published, natural" in lab for lab in labels) and "goal" in labels
    assert [line.get_label() for line in axes[1].get_lines()][:2] == ["btrl", "dreamer"]  # one config each
    assert all(np.max(line.get_xdata()) <= 51000 for line in axes[0].get_lines())  # clipped to our range
    fig = plot_ablation(df, "objective.lambd", n_boot=200)
    assert [line.get_label() for line in fig.axes[0].get_lines()] == ["objective.lambd=0.01",
                                                                       "objective.lambd=0.1"]
    assert len(plot_aggregate(df, n_boot=200).axes) == 2
    with pytest.raises(ConfigError, match="no override"):
        plot_ablation(df, "objective.nope")

    paths = save_all(df, tmp_path / "figs", n_boot=200)
    assert sorted(p.name for p in paths) == ["ablation_objective_lambd.png", "aggregate.png",
                                             "probability_of_improvement.png", "returns.png", "train_returns.png"]
    assert all(_is_png(p) for p in paths)


def test_configs_that_differ_beyond_the_seed_are_separate_and_incidental_keys_are_no_ablation(tmp_path):
    """An experiment=cpu run and a full-size run are two curves; device / paths / callbacks are no ablation."""
    small = {"model": {"cnn_depth": 16, "deter": 100, "stoch": 20, "hidden": 100}, "trainer": {"batch_size": 16}}
    for seed in (0, 1):
        write_run(tmp_path / f"full{seed}", seed=seed, overrides={"device": "cpu", "callbacks.evaluate.every": 5000})
        run = write_run(tmp_path / f"cpu{seed}", seed=seed, overrides={"device": "cuda"})
        config = yaml.safe_load((run / ".hydra" / "config.yaml").read_text())
        config.update(small)
        (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
        overrides = yaml.safe_load((run / ".hydra" / "overrides.yaml").read_text())
        (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides + ["experiment=cpu",
                                                                                   "hydra.run.dir=/x/y"]))
    write_run(tmp_path / "other_videos", seed=0, background="/data/videos",
              overrides={"background.source": "/data/videos"})
    df = load_runs(tmp_path)
    runs = runs_table(df)
    runs = runs.set_index(runs["run"].map(lambda r: Path(r).name))
    assert runs.loc["cpu0", "config"] == runs.loc["cpu1", "config"] == "experiment=cpu"
    assert runs.loc["full0", "config"] == "default config"
    assert ablation_keys(df) == [] and "device" not in df.columns and "background.source" not in df.columns
    assert runs.loc["other_videos", "config"] == ""  # alone in its background: nothing to tell apart
    (builtin,) = [ax for ax in plot_returns(df, n_boot=50).axes if "builtin" in ax.get_title()]
    assert [line.get_label() for line in builtin.get_lines()] == ["btrl [default config]", "btrl [experiment=cpu]"]
    assert len(plot_aggregate(df, n_boot=50).axes[0].get_yticks()) == 3


def _tick_boxes_overlap(fig) -> bool:
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        boxes = [t.get_window_extent(renderer) for t in ax.get_xticklabels() if t.get_text() and t.get_visible()]
        if any(a.overlaps(b) for a, b in zip(boxes, boxes[1:])):
            return True
    return False


def test_aggregate_ticks_are_readable_and_bars_clear_of_the_edges(tmp_path):
    # Returns about 1 (scores ~0.001): the range is tiny, as the learn check's.
    for seed in range(3):
        write_run(tmp_path / f"r{seed}", seed=seed, final=1.0 + 0.02 * seed)
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = plot_aggregate(load_runs(tmp_path), n_boot=200)
    FigureCanvasAgg(fig).draw()
    assert not _tick_boxes_overlap(fig)
    for ax in fig.axes:
        assert 2 <= len([t for t in ax.get_xticklabels() if t.get_text()]) <= 6
        (left, right), bars = ax.get_xlim(), [p.get_x() for p in ax.patches] + [p.get_x() + p.get_width()
                                                                                  for p in ax.patches]
        margin = 0.05 * (max(bars) - min(bars) or 1e-3)
        assert left < min(bars) - margin / 2 and right > max(bars) + margin / 2


def _set_eval_returns(run_dir: Path, returns: Sequence[float]) -> None:
    """Overwrite a fake run's eval/return values, in order (write_run adds noise of ±20)."""
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    values = iter(returns)
    for record in records:
        if "eval/return" in record:
            record["eval/return"] = next(values)
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def test_aggregate_ticks_of_a_narrow_interval_are_distinct(tmp_path):
    # The learn check's plateau: final returns 74.70-74.78, scores 0.07470-0.07478; "%.3g" read 0.0747 thrice.
    for seed, final in enumerate([74.70, 74.75, 74.78]):
        _set_eval_returns(write_run(tmp_path / f"r{seed}", seed=seed, steps=[1000], eval_every=1), [final])
    fig = plot_aggregate(load_runs(tmp_path), n_boot=200)
    for ax in fig.axes:
        labels = ax.xaxis.get_major_formatter().format_ticks(ax.get_xticks())
        assert len(labels) >= 2 and len(set(labels)) == len(labels), labels
        assert all(abs(float(label) - tick) < 0.5 * np.diff(ax.get_xticks()).min()
                   for label, tick in zip(labels, ax.get_xticks()))  # each label is its tick, to its spacing


def test_returns_of_runs_with_other_evaluation_schedules_show_the_steps_all_runs_reach(tmp_path):
    write_run(tmp_path / "a", seed=0, steps=[10_000, 20_000, 30_000], eval_every=1, final=100)
    write_run(tmp_path / "b", seed=1, steps=[7_000, 9_000, 20_000, 30_000], eval_every=1, final=100)
    with pytest.warns(UserWarning, match="only the steps all their runs reach"):
        fig = plot_returns(load_runs(tmp_path), n_boot=50)
    line = fig.axes[0].get_lines()[0]
    assert list(line.get_xdata()) == [10_000, 20_000, 30_000]  # 7k and 9k are run b's alone
    assert line.get_label() == "btrl (n=2)"
    # Schedules that share no step: every point, with its count per step.
    write_run(tmp_path / "a", seed=0, steps=[1_000, 2_000], eval_every=1, final=100)
    write_run(tmp_path / "b", seed=1, steps=[5_000, 6_000], eval_every=1, final=100)
    line = plot_returns(load_runs(tmp_path), n_boot=50).axes[0].get_lines()[0]
    assert list(line.get_xdata()) == [1_000, 2_000, 5_000, 6_000] and line.get_label() == "btrl (n=1 per step)"


def test_train_returns_have_a_readable_axis_label(tmp_path):
    write_run(tmp_path / "a")
    fig = plot_returns(load_runs(tmp_path), tag="train/return", n_boot=50)
    assert fig.axes[0].get_ylabel() == "training episode return"
    assert plot_returns(load_runs(tmp_path), n_boot=50).axes[0].get_ylabel() == "eval return"


def test_reference_without_a_matching_curve_says_so(tmp_path):
    write_run(tmp_path / "run", task="hopper_hop", background="builtin")  # no natural-background curve
    with pytest.warns(UserWarning, match=r"no published curve for hopper_hop \(builtin, up to 50,000 env steps\); "
                                         r"published curves: clean: cartpole_swingup, .*hopper_hop.*; natural"):
        plot_returns(load_runs(tmp_path), reference=True, n_boot=50)


# --------------------------------------------------------------------------------------------------- CLI
def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONWARNINGS": "ignore"}
    return subprocess.run([sys.executable, "-m", "btrl.analysis.cli", *args], check=False, capture_output=True,
                          text=True, cwd=REPO, env=env, timeout=120)


def test_cli_on_fake_multirun(tmp_path):
    root = make_fake_multirun(tmp_path / "sweep", jobs=[{"objective": o, "seed": s}
                                                        for o in ("cvrl", "btrl") for s in (0, 1)])
    result = _cli(str(root), "--out", str(tmp_path / "out"), "--reference", "--n-boot", "200")
    assert result.returncode == 0, result.stderr
    printed = [Path(line) for line in result.stdout.splitlines()]
    assert {p.name for p in printed} == {"returns.png", "aggregate.png", "probability_of_improvement.png",
                                         "train_returns.png"}
    assert all(_is_png(p) for p in printed) and all(p.parent == tmp_path / "out" for p in printed)

    # Without --out: <input>/figures, not the repository's figures/. A run without evaluations is named.
    write_run(root / "9", seed=9, steps=[1000], eval_every=5)
    result = _cli(str(root), "--n-boot", "200")
    assert result.returncode == 0, result.stderr
    assert {Path(line).parent for line in result.stdout.splitlines()} == {root / "figures"}
    assert f"btrl-plot: note: 1 run(s) have no evaluation yet and are not in the eval figures: {root / '9'}" in (
        result.stderr)

    (tmp_path / "empty").mkdir()
    result = _cli(str(tmp_path / "empty"), "--out", str(tmp_path / "out2"))
    assert result.returncode != 0
    assert result.stderr.strip().count("\n") == 0 and "no runs" in result.stderr
    assert not (tmp_path / "out2").exists()
    refused = _cli(str(root), "--n-boot", "0")
    assert refused.returncode == 2 and "--n-boot: must be at least 1, got 0" in refused.stderr


def test_frames_have_stable_dtypes(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no pandas FutureWarnings from our code paths
        df = load_runs(make_fake_multirun(tmp_path / "m", jobs=[{"seed": 0}, {"seed": 1}]))
        mean_and_band(df, n_boot=50)
        aggregate(df, n_boot=50)
    assert df["step"].dtype == np.int64 and df["value"].dtype == np.float64
    assert str(df["seed"].dtype) == "Int64"
    assert isinstance(df, pd.DataFrame)


def test_equal_run_counts_use_rliables_interval_estimates():
    """Where every task has the same number of runs (rliable's score matrix), the interval is rliable's own
    `get_interval_estimates` (percentile stratified bootstrap, seeded), not btrl's resampler."""
    from rliable import library, metrics

    scores = {"a": [0.1, 0.4, 0.35, 0.8], "b": [0.5, 0.6, 0.9, 0.2]}
    matrix = np.array([scores["a"], scores["b"]]).T  # (runs, tasks)
    for name, fn in (("iqm", metrics.aggregate_iqm), ("mean", metrics.aggregate_mean)):
        np.random.seed(3)  # rliable 1.2 resamples with numpy's global generator, whatever random_state says
        points, intervals = library.get_interval_estimates({"x": matrix}, lambda m, fn=fn: np.array([fn(m)]),
                                                           reps=300, random_state=np.random.RandomState(3))
        assert stratified_bootstrap_ci(scores, name, n_boot=300, seed=3) == pytest.approx(
            (points["x"][0], intervals["x"][0, 0], intervals["x"][1, 0]))
    x, y = {"a": [3.0, 4.0, 5.0], "b": [1.0, 2.0, 9.0]}, {"a": [1.0, 2.0], "b": [0.5, 8.0]}
    xs, ys = np.array([x["a"], x["b"]]).T, np.array([y["a"], y["b"]]).T
    np.random.seed(5)
    points, intervals = library.get_interval_estimates(
        {"xy": [xs, ys]}, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=300,
        random_state=np.random.RandomState(5))
    assert probability_of_improvement(x, y, n_boot=300, seed=5) == pytest.approx(
        (points["xy"][0], intervals["xy"][0, 0], intervals["xy"][1, 0]))
    # Reproducible, and the caller's global numpy stream is left where it was.
    np.random.seed(11)
    expected = np.random.rand()
    np.random.seed(11)
    assert stratified_bootstrap_ci(scores, "mean", n_boot=50, seed=1) == stratified_bootstrap_ci(
        {k: list(v) for k, v in scores.items()}, "mean", n_boot=50, seed=1)
    assert np.random.rand() == expected
