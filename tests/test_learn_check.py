"""benchmarks/learn_check.py: the statistics over seeds, the cached random baseline, and a dry run of the script."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from btrl.analysis import report
from cli import cli_env, python, read_metrics

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import learn_check  # noqa: E402


def test_help_says_how_to_run_the_grid():
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "learn_check.py"), "--help"],
                          capture_output=True, text=True, check=True, env=cli_env())
    for word in ("--objectives", "--behaviors", "--seeds", "--background", "--parallel", "--jobs",
                 "--random-only", "one per core", "dreamer_v3", "--row", "--reproduce", "--fresh-episodes"):
        assert word in proc.stdout, word


def test_per_seed_finals_mean_iqm_and_plateau_share():
    from btrl.analysis import iqm, learncheck, stratified_bootstrap_ci

    curves = {0: [77.04, 150, 180, 190], 1: [15, 74, 75, 76], 2: [30, 72, 200, 160]}  # 77.04: off the plateau
    runs = [{"row": "r", "policy": "sample", "objective": "dreamer", "behavior": "dreamer_v3", "background": "none",
             "seed": seed, "eval_steps": [5000, 10000, 15000, 20000], "evals": curve}
            for seed, curve in curves.items()]
    assert [learncheck.final(r["evals"]) for r in runs] == [185.0, 75.5, 180.0]  # mean of the last two
    (group,) = learncheck.groups_of(runs).values()
    s = learncheck.summarize(group, random_mean=50.0, n_boot=500)
    finals = np.array([185.0, 75.5, 180.0])
    assert s["finals"] == finals.tolist() and s["seeds"] == [0, 1, 2]
    assert s["mean"]["return"] == pytest.approx(finals.mean())
    assert s["iqm"]["return"] == pytest.approx(iqm(finals))
    assert s["iqm"]["ci95"] == pytest.approx(list(stratified_bootstrap_ci({learncheck.TASK: finals}, "iqm",
                                                                          n_boot=500)[1:]))
    low, high = s["mean"]["ci95"]
    assert finals.min() <= low <= finals.mean() <= high <= finals.max()
    assert s["mean"]["ratio_to_random"] == pytest.approx(finals.mean() / 50.0)
    assert s["seeds_passed"] == 2 and s["seeds_ending_on_plateau"] == 1  # >= 3 x 50; seed 1 ends at 75, 76
    assert s["plateau_share"] == pytest.approx(4 / 12)
    # A run that lost an evaluation: the curve has a gap there, not a shifted step.
    steps, values = learncheck.curve_matrix([runs[0], {**runs[1], "eval_steps": [5000, 15000, 20000],
                                                       "evals": [15, 75, 76]}])
    assert steps.tolist() == [5000, 10000, 15000, 20000] and np.isnan(values[1, 1]) and values[1, 2] == 75


def test_the_replays_upright_share_per_bin_of_env_steps(tmp_path):
    from btrl.replay import EpisodeReplay

    shares = []
    for seed, cosines in ((0, [[-1.0] * 10, [-1.0] * 5 + [0.9] * 5, [1.0] * 10]), (1, [[-1.0] * 10] * 3)):
        run_dir = tmp_path / f"s{seed}"
        (run_dir / ".hydra").mkdir(parents=True)
        (run_dir / ".hydra" / "config.yaml").write_text("env:\n  action_repeat: 2\n")
        replay = EpisodeReplay(run_dir / "episodes")
        for cos in cosines:  # 10 steps after the first observation: 20 env steps each
            state = np.zeros((11, 5), np.float32)
            state[1:, 1] = cos
            replay.add_episode({"obs": np.zeros((11, 8, 8, 3), np.uint8), "action": np.zeros((11, 1), np.float32),
                                "reward": np.zeros(11, np.float32), "is_first": np.arange(11) == 0,
                                "is_terminal": np.zeros(11, bool), "state": state})
        shares.append(learn_check.replay_upright(run_dir, bin_steps=40))
    assert shares == [[0.25, 1.0], [0.0, 0.0]]  # bins of 40 env steps: episodes 1-2, then episode 3
    assert learn_check.replay_upright(tmp_path / "no_run") == []


def test_random_baseline_is_scored_once_and_cached(tmp_path, monkeypatch):
    cache = tmp_path / "random.json"
    cfg = learn_check.eval_config("smoke", "none", [])
    entry = learn_check.random_baseline(cfg, 3, cache)
    assert entry["episodes"] == 3 and len(entry["returns"]) == 3
    assert entry["ci95"][0] <= entry["mean"] <= entry["ci95"][1]
    assert entry["mean"] == pytest.approx(np.mean(entry["returns"]), abs=1e-3)
    stored = json.loads(cache.read_text())
    assert list(stored) == [learn_check.baseline_key(cfg)] and "length=100" in learn_check.baseline_key(cfg)

    def never(*args, **kwargs):
        raise AssertionError("the cached baseline should have been used")

    monkeypatch.setattr(learn_check, "random_returns", never)
    assert learn_check.random_baseline(cfg, 2, cache) == entry  # enough episodes cached: no env
    monkeypatch.setattr(learn_check, "random_returns", lambda cfg, n: [10.0] * n)
    assert learn_check.random_baseline(cfg, 5, cache)["episodes"] == 5  # more asked for: scored again
    assert json.loads(cache.read_text())[learn_check.baseline_key(cfg)]["mean"] == 10.0


@pytest.mark.slow
def test_dry_run_merges_a_row_into_the_results_and_reproduces_it(tmp_path):
    """Two runs at once at smoke size against a cached random baseline: the check's own files in the results'
    schema, each run's last checkpoint on fresh episodes, the row merged into a results folder, rescored without
    training, and `--reproduce` filling the row's settings in."""
    out, results = tmp_path / "lc", tmp_path / "results"
    command = [str(ROOT / "benchmarks" / "learn_check.py"), "--experiment", "smoke", "--steps",
               "400", "--objectives", "dreamer", "--behaviors", "dreamer_v1", "dreamer_v3", "--background",
               "none", "--parallel", "--jobs", "2", "--random-episodes", "2", "--results", str(results),
               "--out", str(out), "--fresh-episodes", "2", "--row", "smoke_row", "--extra", "env.cache_mb=32"]
    proc = python(*command, timeout=600)
    assert proc.returncode in (0, 1), proc.stdout[-3000:] + proc.stderr[-3000:]  # 1: below the goal
    assert "IQM" in proc.stdout and "plateau" in proc.stdout and "2 fresh episodes at" in proc.stdout
    assert "2 run(s), up to 2 at once" in proc.stdout
    own = json.loads((out / "learn_check.json").read_text())
    merged = json.loads((results / "learn_check.json").read_text())
    assert merged["runs"] == own["runs"] and list(merged["rows"]) == ["smoke_row"]
    assert merged["rows"]["smoke_row"]["extra"] == ["env.cache_mb=32"] and merged["rows"]["smoke_row"]["precision"]
    assert [(r["behavior"], r["policy"]) for r in own["runs"]] == [("dreamer_v1", "mean"), ("dreamer_v3", "mean")]
    for run in own["runs"]:  # the evaluations are the runs' own, at their steps
        logged = [m for m in read_metrics(out / f"dreamer_{run['behavior']}_none_s0") if "eval/return" in m]
        assert run["eval_steps"] == [m["step"] for m in logged]
        assert run["evals"] == [round(m["eval/return"], 2) for m in logged]
    fresh = json.loads((results / "checkpoint_evals.json").read_text())["rows"]
    assert [(r["seed"], r["episodes"], r["eval_seed"], len(r["returns"])) for r in fresh] == [(0, 2, 20000, 2)] * 2
    # what --resume would do with them: keep both (their last checkpoints are at the runs' own 400 steps)
    assert [learn_check.run_status(out / f"dreamer_{b}_none_s0") for b in ("dreamer_v1", "dreamer_v3")] == [
        "finished", "finished"]
    assert (out / "learn_check.png").stat().st_size and (out / "learn_check_finals.png").stat().st_size
    assert json.loads((results / "random_baseline.json").read_text())  # the baseline cached beside them
    # --no-train scores the same runs again; merging twice replaces rather than duplicates. With the training
    # videos too: on clean frames (no videos) the two splits play the same episodes.
    again = python(*command, "--no-train", "--fresh-splits", "eval", "train")
    assert again.returncode == proc.returncode, again.stderr[-3000:]
    assert "2 fresh episodes on the training videos at" in again.stdout
    by_split = {(r["run"], r.get("split", "eval")): r["returns"]
                for r in json.loads((results / "checkpoint_evals.json").read_text())["rows"]}
    assert sorted(split for _, split in by_split) == ["eval", "eval", "train", "train"]
    assert all(by_split[(run, "train")] == by_split[(run, "eval")] for run, _ in by_split)
    table = report.table_checkpoint_evals(report.Results(results), "smoke_row").splitlines()
    assert "| run | seed | policy | videos |" in table[0]  # two runs of seed 0: each named
    assert [tuple(line.split(" | ")[1:5:3]) for line in table[2:]] == [
        ("`dreamer_dreamer_v1_none_s0`", "held-out"), ("`dreamer_dreamer_v1_none_s0`", "training"),
        ("`dreamer_dreamer_v3_none_s0`", "held-out"), ("`dreamer_dreamer_v3_none_s0`", "training")]
    assert [line.split(" | ")[0] != "| " for line in table[2:]] == [True, False, False, False]  # the label once
    def timeless(runs):  # --no-train reads a run's minutes from its metrics, not the subprocess's wall clock
        return [{k: v for k, v in r.items() if k != "train_minutes"} for r in runs]

    assert timeless(json.loads((results / "learn_check.json").read_text())["runs"]) == timeless(merged["runs"])
    assert len(json.loads((results / "checkpoint_evals.json").read_text())["rows"]) == 4
    # --reproduce takes the row's experiment, overrides, objectives, behaviours, backgrounds and seeds.
    args = learn_check.parse_args(["--reproduce", "smoke_row", "--results", str(results), "--steps", "400"])
    assert (args.experiment, args.extra, args.objectives, args.behaviors, args.background, args.seeds) == (
        "smoke", ["env.cache_mb=32"], ["dreamer"], ["dreamer_v1", "dreamer_v3"], ["none"], [0])
    with pytest.raises(SystemExit, match="no row 'nope'"):
        learn_check.parse_args(["--reproduce", "nope", "--results", str(results)])


def test_the_behaviour_defaults_to_the_experiments_own():
    # cpu_best's result is DreamerV3's behaviour: a bare --experiment cpu_best must not train dreamer_v1
    assert learn_check.parse_args(["--experiment", "cpu_best"]).behaviors == ["dreamer_v3"]
    assert learn_check.parse_args([]).behaviors == ["dreamer_v1"]  # experiment=cpu's
    assert learn_check.parse_args(["--experiment", "cpu_best", "--behaviors", "dreamer_v1"]).behaviors == [
        "dreamer_v1"]


def _fake_run(run_dir: Path, steps: int, checkpoint_at: int | None, minutes: float) -> None:
    """A run directory as btrl-train leaves it: its config, metrics and (at env step checkpoint_at) a checkpoint."""
    (run_dir / ".hydra").mkdir(parents=True)
    (run_dir / ".hydra" / "config.yaml").write_text(f"trainer:\n  steps: {steps}\n")
    (run_dir / "metrics.jsonl").write_text(json.dumps({"step": 0, "time": minutes * 60}) + "\n")
    if checkpoint_at is not None:
        (run_dir / "checkpoints").mkdir()
        torch.save({"agent": {}, "optimizers": {}, "counters": {"env_step": checkpoint_at}, "rng": {}},
                   run_dir / "checkpoints" / "latest.pt")


def test_resume_continues_started_runs_keeps_finished_ones_and_starts_the_rest(tmp_path, monkeypatch):
    args = learn_check.parse_args(["--objectives", "btrl", "none", "cvrl", "--out", str(tmp_path), "--resume",
                                   "--steps", "400"])
    finished, started, broken = learn_check.plan(args, tmp_path)
    _fake_run(finished.dir, 400, 400, minutes=20.0)
    _fake_run(started.dir, 400, 200, minutes=9.0)
    _fake_run(broken.dir, 400, None, minutes=1.0)  # stopped before its first checkpoint
    assert [learn_check.run_status(r.dir) for r in (finished, started, broken)] == ["finished", "started", "new"]
    assert learn_check.run_status(tmp_path / "no_run") == "new"

    launched = []

    class FakeProcess:  # a btrl-train run that ends at once, having logged 30 minutes in all
        def __init__(self, command, **kwargs):
            launched.append(command)
            run_dir = Path(next(c for c in command if c.startswith("hydra.run.dir=")).split("=", 1)[1])
            if run_dir.exists() and (run_dir / "metrics.jsonl").exists():
                (run_dir / "metrics.jsonl").write_text(json.dumps({"step": 400, "time": 1800.0}) + "\n")

        def wait(self):
            return 0

    monkeypatch.setattr(learn_check.subprocess, "Popen", FakeProcess)
    seconds = learn_check.train([finished, started, broken], args)
    assert [c[-1] for c in launched] == [f"resume={started.dir}", "trainer.steps=400"]  # the finished one kept
    assert (finished.dir / "checkpoints" / "latest.pt").exists() and not broken.dir.exists()  # the broken one anew
    assert seconds[finished.dir] == 1200.0 and seconds[started.dir] == 1800.0  # both parts of the resumed one
    assert "resume=" not in " ".join(started.command(args)) and started.command(args, resume=True)[:-1] == \
        started.command(args)


@pytest.mark.parametrize("parallel", [False, True])
def test_a_run_another_check_trains_waits_for_it_and_is_then_kept(tmp_path, monkeypatch, parallel):
    # Two checks share an out folder: this one must neither resume the other's run nor remove its directory.
    import fcntl

    args = learn_check.parse_args(["--objectives", "none", "btrl", "--out", str(tmp_path), "--steps", "400"]
                                  + (["--parallel", "--jobs", "2", "--threads", "1"] if parallel else []))
    theirs, ours = learn_check.plan(args, tmp_path)
    _fake_run(theirs.dir, 400, None, minutes=1.0)  # the other check's run, before its first checkpoint
    other_check = open(tmp_path / f"{theirs.name}.lock", "a")
    fcntl.flock(other_check, fcntl.LOCK_EX | fcntl.LOCK_NB)
    launched, held = [], []

    class FakeProcess:  # our run; while it trains, the other check finishes its run and lets it go
        def __init__(self, command, **kwargs):
            launched.append(command)
            held.append(learn_check.claim(ours) is None)  # this check holds our run's lock meanwhile
            (theirs.dir / "checkpoints").mkdir()
            torch.save({"agent": {}, "optimizers": {}, "counters": {"env_step": 400}, "rng": {}},
                       theirs.dir / "checkpoints" / "latest.pt")
            other_check.close()

        def wait(self):
            return 0

        poll = wait

    monkeypatch.setattr(learn_check.subprocess, "Popen", FakeProcess)
    seconds = learn_check.train([theirs, ours], args)
    assert [c[-1] for c in launched] == ["trainer.steps=400"] and f"hydra.run.dir={ours.dir}" in launched[0]
    assert held == [True]
    assert (theirs.dir / "checkpoints" / "latest.pt").exists()  # kept, although this check had no --resume
    assert seconds[theirs.dir] == 60.0 and set(seconds) == {theirs.dir, ours.dir}
    assert learn_check.claim(theirs) is not None and learn_check.claim(ours) is not None  # both let go


def test_threads_per_run_keep_the_callers_setting(monkeypatch):
    monkeypatch.setattr(learn_check.os, "cpu_count", lambda: 8)
    args = learn_check.parse_args(["--parallel", "--jobs", "2"])
    assert learn_check.run_threads(args, {}, jobs=2) == 4  # cores / runs at once
    assert learn_check.run_threads(args, {}, jobs=1) == 8  # one run: every core
    assert learn_check.run_threads(args, {"OMP_NUM_THREADS": "1"}, jobs=1) == 1  # a check beside another
    assert learn_check.run_threads(args, {"OMP_NUM_THREADS": "junk"}, jobs=2) == 4
    args = learn_check.parse_args(["--parallel", "--threads", "3"])
    assert learn_check.run_threads(args, {"OMP_NUM_THREADS": "1"}, jobs=2) == 3
    with pytest.raises(SystemExit):
        learn_check.parse_args(["--threads", "0"])


def test_the_eval_config_takes_an_override_that_only_a_runs_behaviour_has():
    # behavior.actor_grad exists in dreamer_v3 only: the check's random baseline composes with a run's groups.
    cfg = learn_check.eval_config("smoke", "none", ["behavior.actor_grad=backprop"], "dreamer", "dreamer_v3")
    assert cfg.behavior.actor_grad == "backprop" and cfg.objective._target_.endswith("ReconstructionObjective")
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException):
        learn_check.eval_config("smoke", "none", ["behavior.actor_grad=backprop"])  # dreamer_v1 has no such key


def test_runs_import_the_code_of_the_checkout_the_check_started_from(tmp_path):
    """Even where PYTHONPATH or an editable install names another checkout, a run imports this one's src."""
    other = tmp_path / "other" / "btrl"
    other.mkdir(parents=True)
    (other / "__init__.py").write_text("")
    args = learn_check.parse_args(["--parallel", "--jobs", "2", "--threads", "1"])
    env = learn_check.run_env(args, dict(cli_env(), PYTHONPATH=str(other.parent)), jobs=2)
    assert env["PYTHONPATH"].split(os.pathsep) == [str(ROOT / "src"), str(other.parent)]
    assert env["OMP_NUM_THREADS"] == "1"
    proc = subprocess.run([sys.executable, "-c", "import btrl; print(btrl.__file__)"], env=env, cwd=tmp_path,
                          capture_output=True, text=True, check=True)
    assert Path(proc.stdout.strip()) == ROOT / "src" / "btrl" / "__init__.py"
