"""benchmarks/bench_repr.py's curves (--probe-at), policy datasets (--policy-run) and default action controls, and
btrl.analysis.representation's curve figure and control-relative table, at --quick sizes."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cli import python, train
from btrl.analysis.representation import curves, plot_curves, summarize, table
from btrl.envs import list_videos, make_env

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_repr as repr_benchmark  # noqa: E402  (the module; bench_repr below runs it)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """The --quick natural-cartpole dataset, rendered once for this file's benchmark calls (each gets a copy)."""
    folder = tmp_path_factory.mktemp("rendered")
    proc = python("benchmarks/bench_repr.py", "--quick", "--report-only", "--tasks", "cartpole_swingup",
                  "--backgrounds", "builtin", "--variants", "none", "--cache", folder / "data",
                  "--out", folder / "repr.json", "--figure", folder / "repr.png", "--jobs", "0", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return folder / "data"


def bench_repr(tmp_path: Path, *args: str, out: str = "repr.json") -> dict:
    """`bench_repr.py --quick` on cartpole with natural backgrounds, caches and outputs in tmp_path; its results."""
    proc = python("benchmarks/bench_repr.py", "--quick", "--tasks", "cartpole_swingup", "--backgrounds", "builtin",
                  "--cache", tmp_path / "data", "--out", tmp_path / out, "--figure", tmp_path / "repr.png",
                  "--jobs", "0", *args, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return {"rows": json.loads((tmp_path / out).read_text())["rows"], "stdout": proc.stdout}


def _state(rows: list[dict], variant: str, updates: int, data: str = "random") -> dict:
    (row,) = [r for r in rows if (r["variant"], r["target"], r["updates"], r.get("data")) ==
              (variant, "state", updates, data)]
    return row


# ------------------------------------------------------------------------------------------------- the env
def test_the_natural_obs_is_the_clean_render_outside_the_background_mask():
    env = make_env("cartpole_swingup", background="builtin", episode_length=20, seed=3)
    plain = make_env("cartpole_swingup", background="builtin", episode_length=20, seed=3)
    env.clean_obs_in_info = True
    try:
        for action in (None, 1.0, -1.0, -1.0):
            if action is None:
                (obs, info), other = env.reset(seed=3), plain.reset(seed=3)[0]
            else:
                obs, _, _, _, info = env.step(np.full(1, action))
                other = plain.step(np.full(1, action))[0]
            np.testing.assert_array_equal(obs, other)  # the observation itself is unchanged by the option
            background = env.unwrapped.background_mask  # (H, W) bool, of this render
            clean = info["clean_obs"]
            assert clean.shape == obs.shape == (64, 64, 3) and clean.dtype == np.uint8
            assert 0 < background.mean() < 1
            np.testing.assert_array_equal(obs[~background], clean[~background])  # the agent's pixels
            assert (obs[background] != clean[background]).any()  # the footage behind it
        assert "clean_obs" not in plain.reset(seed=3)[1]  # off by default: vector envs ship one frame a step
    finally:
        env.close()
        plain.close()


# ------------------------------------------------------------------------------------------------ the figure
def _synthetic_rows() -> list[dict]:
    rows = []
    levels = {"none": (0.0, 0.1), "btrl": (0.1, 0.4), "oracle_w10": (0.3, 0.7)}
    for data, shift in (("random", 0.0), ("policy:best", 0.1)):
        for variant, (first, last) in levels.items():
            for seed in (0, 1):
                for updates, r2 in ((500, first), (2000, last)):
                    rows.append({"variant": variant, "task": "cartpole_swingup", "background": "builtin",
                                 "seed": seed, "target": "state", "updates": updates, "data": data,
                                 "r2_mean": r2 + shift + 0.02 * seed, "final_loss": 1.0})
        for window, r2 in ((15, 0.2), (50, 0.25)):
            rows.append({"variant": f"actions@{window}", "task": "cartpole_swingup", "background": "builtin",
                         "seed": 0, "target": "state", "updates": 0, "data": data, "r2_mean": r2 + shift,
                         "final_loss": 0.0})
    return rows


def test_plot_curves_draws_one_line_per_variant_and_dataset(tmp_path):
    rows = _synthetic_rows()
    drawn = plot_curves(rows, tmp_path / "curves.png", "cartpole_swingup", "builtin")
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    assert drawn == {"random": ["none", "btrl", "oracle_w10"], "policy:best": ["none", "btrl", "oracle_w10"]}
    lines = curves(rows, "cartpole_swingup", "builtin")
    # mean over the two seeds, min-max band, one point per update count; the controls are no curve
    np.testing.assert_allclose(lines["random"]["btrl"], [(500, 0.11, 0.10, 0.12), (2000, 0.41, 0.40, 0.42)])
    assert lines["policy:best"]["oracle_w10"][-1][1] == pytest.approx(0.81)
    with pytest.raises(ValueError, match="no probe rows"):
        plot_curves(rows, tmp_path / "none.png", "cheetah_run", "builtin")


def test_a_reward_scale_gets_its_own_panel_with_the_datasets_oracle_as_its_ceiling(tmp_path):
    rows = _synthetic_rows()
    for r in [r for r in rows if r["variant"] in ("none", "btrl") and r["data"] == "random"]:
        rows.append(dict(r, variant=f"{r['variant']}_r100", overrides=[f"objective={r['variant']}",
                                                                        "model.reward_scale=100"]))
    drawn = plot_curves(rows, tmp_path / "curves.png", "cartpole_swingup", "builtin")
    assert drawn == {"random": ["none", "btrl", "oracle_w10"], "random x100": ["none_r100", "oracle_w10", "btrl_r100"],
                     "policy:best": ["none", "btrl", "oracle_w10"]}
    from PIL import Image
    width, height = Image.open(tmp_path / "curves.png").size
    assert height > 1.8 * 4.5 * 90 and width < 2.2 * 7.5 * 90  # three panels in two columns


def test_the_curve_table_has_a_column_per_update_count_seeds_per_count_and_the_controls_flat():
    from btrl.analysis import report
    rows = _synthetic_rows()
    rows = [r for r in rows if not (r["variant"] == "none" and r["seed"] == 1 and r["updates"] == 500)]
    rows += [dict(r, variant="btrl_r100", overrides=["objective=btrl", "model.reward_scale=100"])
             for r in rows if r["variant"] == "btrl"]
    res = {"representation": {"rows": rows}}
    text = report.render_table(res, "representation_curve", " data=policy:best scale=1")
    lines = text.strip().splitlines()
    assert lines[0] == "| variant | 500 updates | 2000 updates | seeds |"
    assert lines[2:] == ["| `none` | 0.10 | 0.21 (0.20–0.22) | 1, 2 |",  # seed 1's 500-update row is missing
                         "| `btrl` | 0.21 (0.20–0.22) | 0.51 (0.50–0.52) | 2 |",
                         "| `oracle_w10` | 0.41 (0.40–0.42) | 0.81 (0.80–0.82) | 2 |",
                         "| `actions@15` (no model) | 0.30 | 0.30 | 1 |",
                         "| `actions@50` (no model) | 0.35 | 0.35 | 1 |"]
    assert "`btrl_r100`" in report.render_table(res, "representation_curve", " data=policy:best")  # every scale
    assert "`btrl`" not in report.render_table(res, "representation_curve", " scale=100")
    with pytest.raises(ValueError, match="more than one update count"):
        report.render_table(res, "representation_curve", " task=cheetah_run")


def test_a_probe_held_by_a_point_run_and_a_curves_run_counts_once_in_each_view():
    from btrl.analysis import report
    base = dict(task="cartpole_swingup", background="builtin", target="state", data="random", variant="btrl",
                overrides=["objective=btrl"])
    point = dict(base, seed=0, updates=500, r2_mean=0.10)  # a run of 500 updates (no run_updates: older rows)
    curve = [dict(base, seed=0, updates=n, run_updates=2000, r2_mean=v) for n, v in ((500, 0.30), (2000, 0.50))]
    other_seed = dict(base, seed=1, updates=500, run_updates=2000, r2_mean=0.20)
    rows = [point, *curve, other_seed]
    keys = {repr_benchmark.REPR_KEY(r) for r in rows}
    assert len(keys) == 4  # the results file keeps both runs' probes at 500
    (at_500,) = [s for s in summarize([r for r in rows if r["updates"] == 500]) if s["target"] == "state"]
    assert (at_500["seeds"], at_500["mean"]) == (2, pytest.approx(0.15))  # seed 0's point run, seed 1's curve
    assert curves(rows, "cartpole_swingup", "builtin")["random"]["btrl"] == [
        (500, pytest.approx(0.25), pytest.approx(0.20), pytest.approx(0.30)), (2000, 0.50, 0.50, 0.50)]
    table_text = report.render_table({"representation": {"rows": rows}}, "representation_curve", "")
    assert "| `btrl` | 0.25 (0.20–0.30) | 0.50 | 2, 1 |" in table_text
    with pytest.raises(ValueError, match="prefer"):
        from btrl.analysis.representation import one_per_probe
        one_per_probe(rows, "longest")


def test_the_table_keeps_datasets_apart_and_reads_each_against_the_best_action_control():
    rows = [r for r in _synthetic_rows() if r["updates"] in (0, 2000)]
    # the two datasets are never averaged together
    means = {(s["variant"], s["data"]): s["mean"] for s in summarize(rows) if s["target"] == "state"}
    assert means["btrl", "random"] == pytest.approx(0.41) and means["btrl", "policy:best"] == pytest.approx(0.51)
    text = table(rows, against_controls=True)
    lines = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines()[2:]}
    assert set(lines) == {"none", "btrl", "oracle_w10", "actions@15", "actions@50", "none (policy:best)",
                          "btrl (policy:best)", "oracle_w10 (policy:best)", "actions@15 (policy:best)",
                          "actions@50 (policy:best)"}
    # btrl 0.40 / 0.42 over the seeds against actions@50's 0.25 (the best control of its dataset): +0.16 (+0.15–+0.17)
    assert lines["btrl"].endswith("| – | +0.16 (+0.15–+0.17) |")
    assert lines["btrl (policy:best)"].endswith("| – | +0.16 (+0.15–+0.17) |")  # 0.51 against 0.35
    assert lines["actions@50"].endswith("| – | – |")
    assert "best actions@W" not in table(rows)  # the docs' table, unchanged without the option


# ---------------------------------------------------------------------------------------------- the benchmark
def test_action_controls_are_on_by_default_for_every_task(rendered, tmp_path):
    shutil.copytree(rendered, tmp_path / "data")  # cheetah's dataset is rendered here
    proc = python("benchmarks/bench_repr.py", "--quick", "--report-only", "--tasks", "cartpole_swingup",
                  "cheetah_run", "--backgrounds", "builtin", "--variants", "none", "--cache", tmp_path / "data",
                  "--out", tmp_path / "repr.json", "--figure", tmp_path / "repr.png", "--jobs", "0", timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads((tmp_path / "repr.json").read_text())["rows"]
    assert {(r["variant"], r["task"], r["background"], r["target"], r["data"]) for r in rows} == {
        (f"actions@{w}", t, b, g, "random") for w in (15, 50) for t in ("cartpole_swingup", "cheetah_run")
        for b in ("builtin",) for g in ("state", "reward")}
    assert all(np.isfinite(r["r2_mean"]) for r in rows)
    assert "state R² natural − best actions@W" in proc.stdout


@pytest.mark.slow
def test_probe_at_two_counts_probes_one_run_twice_and_matches_a_run_of_the_first_count(rendered, tmp_path):
    shutil.copytree(rendered, tmp_path / "data")
    # A checkpoint after every update: it changes nothing the run computes, and is gone once the rows are stored.
    curve = bench_repr(tmp_path, "--variants", "none", "--probe-at", "2", "4", "--controls", "--checkpoint-every", "1")
    assert (tmp_path / "data" / "checkpoints").is_dir() and not list((tmp_path / "data" / "checkpoints").iterdir())
    rows = curve["rows"]
    assert {(r["updates"], r["run_updates"], r["data"]) for r in rows} == {(2, 4, "random"), (4, 4, "random")}
    assert {r["target"] for r in rows if r["updates"] == 2} == {r["target"] for r in rows if r["updates"] == 4}
    early, late = _state(rows, "none", 2), _state(rows, "none", 4)
    # a second probe of a further-trained model, not a copy of the first
    assert early["r2"] != late["r2"] and early["final_loss"] != late["final_loss"]
    # what the loss was made of at each count: its terms over the same last updates as final_loss
    assert {"loss/objective", "loss/reward", "loss/kl"} <= late["loss_terms"].keys()
    assert late["loss_terms"]["loss/model"] == pytest.approx(late["final_loss"], rel=1e-5)
    assert early["loss_terms"] != late["loss_terms"]
    assert late["train_seconds"] > early["train_seconds"]
    assert (tmp_path / "repr_curves_cartpole_swingup_builtin.png").stat().st_size > 10_000
    # The first 2 updates of the curve's run are those of a 2-update run: its point is that run's model.
    point = bench_repr(tmp_path, "--variants", "none", "--updates", "2", "--controls", out="point.json")["rows"]
    assert _state(point, "none", 2)["r2"] == pytest.approx(early["r2"], abs=1e-6)
    assert _state(point, "none", 2)["run_updates"] == 2


@pytest.fixture(scope="module")
def cartpole_run(tmp_path_factory):
    """A smoke run on natural cartpole through the real CLI: the policy of the policy dataset."""
    run_dir = tmp_path_factory.mktemp("policy") / "smoke_policy"
    train("experiment=smoke", "objective=cvrl", "task=cartpole_swingup", f"hydra.run.dir={run_dir}")
    return run_dir


@pytest.mark.slow
def test_policy_dataset_is_the_runs_actor_on_clean_frames_recorded_natural(cartpole_run, rendered, tmp_path):
    shutil.copytree(rendered, tmp_path / "data")
    from btrl.replay import EpisodeReplay
    from btrl.restore import restore_run

    result = bench_repr(tmp_path, "--variants", "none", "--policy-run", str(cartpole_run), "--controls", "15")
    rows = result["rows"]
    assert {r["data"] for r in rows} == {"random", "policy:smoke_policy"}
    for data in ("random", "policy:smoke_policy"):  # every probe and the control, on each dataset
        assert {r["target"] for r in rows if r["data"] == data and r["variant"] == "none"} >= {
            "state", "reward", "state@15", "background"}
        assert [r for r in rows if (r["data"], r["variant"], r["target"]) == (data, "actions@15", "state")]
    assert "| none (policy:smoke_policy) | cartpole_swingup |" in result["stdout"]
    folders = sorted(p.name for p in (tmp_path / "data").iterdir() if p.is_dir())
    random_dir, policy_dir = folders  # the policy's cache is its own folder, named by the run and its checkpoint
    assert policy_dir.startswith(random_dir + "_policy-smoke_policy-step400-")
    policy = json.loads((tmp_path / "data" / policy_dir / "policy.json").read_text())
    assert policy["run"] == str(cartpole_run.resolve()) and policy["env_step"] == 400

    replay = EpisodeReplay(tmp_path / "data" / policy_dir / "probe_train", capacity_frames=10**9)
    replay.load()
    episodes = replay.episodes()
    assert len(episodes) == 4 and not (tmp_path / "data" / policy_dir / "wm").exists()
    random_replay = EpisodeReplay(tmp_path / "data" / random_dir / "probe_train", capacity_frames=10**9)
    random_replay.load()
    assert not np.allclose(random_replay.episodes()[0]["action"], episodes[0]["action"])
    # Replay episode 0 with the run's actor on the clean frames: the same actions, and the recorded frames are the
    # natural ones of the same physics (the agent's pixels clean, the footage of a training video behind them).
    agent = restore_run(cartpole_run).agent
    env = make_env("cartpole_swingup", background="builtin", split="train", seed=50_000, episode_length=60)
    env.clean_obs_in_info = True
    episode, differs = episodes[0], []
    try:
        with torch.random.fork_rng():
            torch.manual_seed(50_000)
            obs, info = env.reset(seed=50_000)
            state = agent.initial_state(1, "cpu")
            for t in range(1, len(episode["action"])):
                np.testing.assert_array_equal(episode["obs"][t - 1], obs)
                assert str(episode["video"][t - 1]) in list_videos("builtin", "train")
                action, state = agent.act(torch.as_tensor(info["clean_obs"])[None], state, explore=False)
                np.testing.assert_allclose(episode["action"][t], action[0].numpy(), atol=1e-6)
                with torch.random.fork_rng():  # what it would have done on the natural frame, off the record
                    on_natural, _ = agent.act(torch.as_tensor(obs)[None], state, explore=False)
                differs.append(not np.allclose(on_natural[0].numpy(), episode["action"][t], atol=1e-6))
                obs, _, _, _, info = env.step(episode["action"][t])
    finally:
        env.close()
    assert any(differs)  # the actor on the natural frames would have acted otherwise


def test_an_exported_policy_acts_as_its_run_without_the_training_state(cartpole_run, tmp_path):
    from btrl.restore import export_policy, restore_run

    export = export_policy(cartpole_run, tmp_path / "cartpole_smoke_policy")
    run, exported = restore_run(cartpole_run), restore_run(export)
    assert exported.env_step == run.env_step == 400
    weights = run.agent.state_dict()
    assert weights.keys() == exported.agent.state_dict().keys()
    for name, value in exported.agent.state_dict().items():
        assert torch.equal(value, weights[name]), name
    size = lambda d: (d / "checkpoints" / "latest.pt").stat().st_size  # noqa: E731
    assert size(export) < 0.6 * size(cartpole_run)  # no optimiser moments, no RNG streams
    assert repr_benchmark.policy_of(export)["data"] == "policy:cartpole_smoke_policy"
    proc = train("experiment=smoke", "objective=cvrl", "task=cartpole_swingup", f"resume={export}",
                 "trainer.steps=800", check=False)
    assert proc.returncode != 0 and "exported from run smoke_policy" in proc.stderr, proc.stderr[-2000:]


@pytest.mark.slow
def test_each_finished_run_is_stored_at_once_and_skip_stored_continues_the_grid_on_another_machine(
        rendered, tmp_path, monkeypatch):
    shutil.copytree(rendered, tmp_path / "data")
    out = tmp_path / "repr.json"
    argv = ["--quick", "--tasks", "cartpole_swingup", "--backgrounds", "builtin", "--variants", "none", "btrl",
            "--controls", "--jobs", "0", "--cache", str(tmp_path / "data"), "--out", str(out),
            "--figure", str(tmp_path / "repr.png")]
    real, calls = repr_benchmark.run_one, []

    def stops_at_the_second_run(job: tuple) -> list[dict]:
        calls.append(job[0])
        if len(calls) == 2:
            raise RuntimeError("the machine went away")
        return real(job)

    monkeypatch.setattr(repr_benchmark, "run_one", stops_at_the_second_run)
    with pytest.raises(RuntimeError, match="went away"):
        repr_benchmark.main(argv)
    data = json.loads(out.read_text())
    first = [r for r in data["rows"] if r["variant"] == "none"]
    assert first and {r["variant"] for r in data["rows"]} == {"none"}  # the first run's rows, before the stop
    (meta,) = data["meta"]["runs"]
    assert meta["finished"] is False and meta["variants"] == ["none"]

    # Another machine: only the results file came along (a fresh cache, no partial file, no checkpoints).
    shutil.rmtree(tmp_path / "data")
    shutil.copytree(rendered, tmp_path / "data")
    calls.clear()
    monkeypatch.setattr(repr_benchmark, "run_one", lambda job: calls.append(job[0]) or real(job))
    repr_benchmark.main([*argv, "--skip-stored"])
    assert calls == ["btrl"]  # none's run is not made again
    data = json.loads(out.read_text())
    assert {r["variant"] for r in data["rows"]} == {"none", "btrl"}
    assert [r for r in data["rows"] if r["variant"] == "none"] == first  # the stored rows, not new ones
    assert [(m["finished"], m["variants"]) for m in data["meta"]["runs"]] == [(False, ["none"]),
                                                                            (True, ["btrl", "none"])]
    # A run the file holds only some probes of (here its count 3, not 2) is made again, and each probe is stored once.
    calls.clear()
    repr_benchmark.main([*argv, "--skip-stored", "--probe-at", "2", "3"])
    assert calls == ["none", "btrl"]
    keys = [repr_benchmark.REPR_KEY(r) for r in json.loads(out.read_text())["rows"]]
    # Once each: the 3-update runs made again replace their probes at 3 and add those at 2 (their run's length, 3).
    assert len(keys) == len(set(keys)) and {(k[5], k[7]) for k in keys} == {(2, 3), (3, 3)}
    # Without the flag the results file is not read: the same call trains both again.
    shutil.rmtree(tmp_path / "data")
    shutil.copytree(rendered, tmp_path / "data")
    calls.clear()
    repr_benchmark.main(argv)
    assert calls == ["none", "btrl"]


def _running(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie (one that has exited but is not yet reaped)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow
def test_a_stopped_benchmark_takes_its_workers_with_it_and_leaves_their_checkpoint(rendered, tmp_path):
    import os
    import signal
    import subprocess
    import time

    from cli import ROOT, cli_env

    shutil.copytree(rendered, tmp_path / "data")
    proc = subprocess.Popen([sys.executable, "benchmarks/bench_repr.py", "--quick", "--tasks", "cartpole_swingup",
                             "--backgrounds", "builtin", "--variants", "none", "--controls", "--updates", "100000",
                             "--checkpoint-every", "1", "--jobs", "1", "--cache", str(tmp_path / "data"),
                             "--out", str(tmp_path / "repr.json"), "--figure", str(tmp_path / "repr.png")],
                            cwd=ROOT, env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoints, children = tmp_path / "data" / "checkpoints", set()
    try:
        deadline = time.monotonic() + 120
        while not (checkpoints.is_dir() and list(checkpoints.glob("*.pt"))):  # a worker is training
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        children |= {int(c) for task in Path(f"/proc/{proc.pid}/task").iterdir()
                     for c in (task / "children").read_text().split()}
        assert children  # the pool's worker (and multiprocessing's resource tracker)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM
        deadline = time.monotonic() + 30
        while (alive := {pid for pid in children if _running(pid)}):
            assert time.monotonic() < deadline, f"workers {alive} outlived the benchmark"
            time.sleep(0.2)
    finally:
        proc.kill()
        for pid in children:  # what a broken stop would leave training
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
    (checkpoint,) = checkpoints.glob("*.pt")
    assert torch.load(checkpoint, weights_only=False)["losses"]  # what the next call resumes from
