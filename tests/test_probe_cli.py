"""State in the replay, `btrl-probe` and the swing-up probe on a real run, the Probe callback, bench_repr --quick."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from cli import ROOT, python, read_metrics, train
from btrl.envs.backgrounds import list_videos

pytestmark = pytest.mark.slow

TARGETS = {"state", "reward", "state@1", "state@15", "state_seen", "background"}


def test_env_reports_the_task_state_and_the_background_frame():
    from btrl.envs import make_env

    env = make_env("cartpole_swingup", background="builtin", episode_length=20, seed=3)
    try:
        _, info = env.reset(seed=3)
        physics = env.unwrapped.physics
        # cartpole's observation: cart position, cos/sin of the pole angle, then the two velocities.
        assert env.unwrapped.state_names == ["position[0]", "position[1]", "position[2]", "velocity[0]",
                                             "velocity[1]"]
        assert info["observation"].dtype == np.float32 and info["observation"].shape == (5,)
        np.testing.assert_allclose(info["observation"][0], physics.named.data.qpos["slider"][0], atol=1e-6)
        np.testing.assert_allclose(info["observation"][1], np.cos(physics.named.data.qpos["hinge_1"][0]), atol=1e-6)
        first_frame = info["frame"]
        assert info["video"] in env.videos
        _, _, _, _, info = env.step(np.ones(1))
        assert info["frame"] == (first_frame + 1) % len(env.frames)
    finally:
        env.close()
    clean = make_env("cheetah_run", background="none", episode_length=20)
    try:
        _, info = clean.reset()
        assert info["observation"].shape == (17,) and (info["video"], info["frame"]) == ("none", -1)
    finally:
        clean.close()


def test_collector_episodes_carry_state_video_and_frame(tmp_path):
    from btrl.agent import Agent
    from btrl.behavior import ActorCritic
    from btrl.collect import Collector, env_factories, vector_env
    from btrl.objectives import InfoNCEObjective
    from btrl.replay import EpisodeReplay
    from btrl.world_model.world_model import WorldModel

    wm = WorldModel((3, 64, 64), 1, lambda **kw: InfoNCEObjective(**kw), cnn_depth=4, deter=16, stoch=8,
                    hidden=16, reward_units=16, reward_layers=1)
    agent = Agent(wm, ActorCritic(wm.feat_dim, 1, horizon=2, actor_units=8, actor_layers=1, critic_units=8,
                                  critic_layers=1))
    envs = vector_env(env_factories(1, seed=0, task="cartpole_swingup", background="builtin", episode_length=20))
    collector = Collector(envs, agent, seed=0)
    episodes = []
    try:
        while len(episodes) < 2:  # the second episode is collected by the (untrained) agent
            episodes += collector.step(random_action=not episodes)
    finally:
        collector.close()
    replay = EpisodeReplay(tmp_path, capacity_frames=1000)
    for ep in episodes:
        assert ep["state"].shape == (11, 5) and ep["frame"].shape == (11,) and ep["video"].dtype.kind == "U"
        assert len(set(ep["video"])) == 1  # one video per episode, advancing one frame per step
        assert (np.diff(ep["frame"]) == 1).sum() >= 9
        replay.add_episode(ep)
    replay.load()
    np.testing.assert_array_equal(replay.episodes()[0]["state"], episodes[0]["state"])
    assert set(replay.sample(2, 4)) == {"obs", "action", "reward", "is_first", "is_terminal"}
    assert replay.sample(2, 4, keys=("state",))["state"].shape == (2, 4, 5)


@pytest.fixture(scope="module")
def cartpole_run(tmp_path_factory):
    """A smoke run on cartpole (CVRL), shared by `btrl-probe`, the swing-up probe and the critic probe."""
    run_dir = tmp_path_factory.mktemp("probe") / "run"
    train("experiment=smoke", "objective=cvrl", "task=cartpole_swingup", f"hydra.run.dir={run_dir}")
    return run_dir


def test_btrl_probe_on_a_smoke_run_writes_every_target(cartpole_run, tmp_path):
    run_dir = cartpole_run
    proc = python("-m", "btrl.probe", run_dir, "--episodes", "4")
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((run_dir / "probe.json").read_text())
    assert report["env_step"] == 400 and report["task"] == "cartpole_swingup"
    assert set(report["results"]) == {"actor", "random"}
    for results in report["results"].values():
        assert set(results) == TARGETS
        assert len(results["state"]["r2"]) == 5 and len(results["background"]["r2"]) == 64  # x, cos, sin, 2 vel
        assert results["state@15"]["n_test"] == results["state"]["n_test"] - 4 * 15
        # leakage: first halves of the training episodes fit, second halves score
        assert results["background"]["n_test"] == 4 * (51 - 51 // 2)
        # state_seen: training episodes 0 and 2 fit, 1 and 3 score
        assert results["state_seen"]["n_train"] == results["state_seen"]["n_test"] == 2 * 51
        # per-video R²: the state on the eval videos, state_seen on the training videos
        assert results["state"]["r2_by_group"] and set(results["state"]["r2_by_group"]) <= set(
            list_videos("builtin", "eval"))
        assert set(results["state_seen"]["r2_by_group"]) <= set(list_videos("builtin", "train"))
        assert all(np.isfinite(r["r2_mean"]) for r in results.values())
    assert "state@15" in proc.stdout and "background" in proc.stdout
    bad = python("-m", "btrl.probe", tmp_path / "missing", timeout=60)
    assert bad.returncode == 2 and "btrl-probe: error:" in bad.stderr


def btrl_probe(*args: str) -> subprocess.CompletedProcess:
    return python("-m", "btrl.probe", *args)


def test_btrl_probe_help_explains_every_argument_with_its_default():
    proc = btrl_probe("--help")
    assert proc.returncode == 0
    text = " ".join(proc.stdout.split())  # argparse wraps lines
    assert "RUN_DIR a training run's directory" in text
    assert "(default: actor random)" in text and "(default 0)" in text and "(default 10;" in text
    for flag in ("--episodes", "--policies", "--horizons", "--seed", "--device"):
        assert text.split(flag)[-1].split("--")[0].strip(" ]."), flag  # each flag has words after it


def test_btrl_probe_says_why_state_seen_is_missing_with_few_episodes(cartpole_run, tmp_path):
    proc = btrl_probe(str(cartpole_run), "--episodes", "2", "--policies", "random", "--horizons", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    notes = [line for line in proc.stderr.splitlines() if line.startswith("btrl-probe: note:")]
    assert len(notes) == 1 and "state_seen" in notes[0] and "at least 4" in notes[0]
    report = json.loads((cartpole_run / "probe.json").read_text())
    assert "state_seen" not in report["results"]["random"] and "state" in report["results"]["random"]


def test_swingup_probe_on_the_smoke_run(cartpole_run, tmp_path):
    """benchmarks/swingup_probe.py on a real run (its scripted policy: tests/test_swingup_probe.py)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import swingup_probe

    run_dir = cartpole_run
    report = swingup_probe.main([str(run_dir), "--episodes", "1", "--json", str(tmp_path / "swingup.json")])
    assert json.loads((tmp_path / "swingup.json").read_text()) == json.loads(json.dumps(report))
    assert report["env_step"] == 400 and set(report["results"]) == {"agent", "swingup"}
    for (result,) in report["results"].values():
        assert result["seed"] == 0 and 0 <= result["upright_share"] <= 1 and result["reward_mae"] >= 0
        assert all(np.isfinite(result[k]) for k in ("return", "predicted_return", "open_loop_real",
                                                       "open_loop_predicted", "value_other"))
    # The scripted episode is the policy's, whatever the agent: its return is that of playing it directly.
    from btrl.envs import make_env

    env = make_env(task="cartpole_swingup", background="builtin", split="eval", seed=0, episode_length=100)
    _, info = env.reset(seed=0)
    total, done = 0.0, False
    while not done:
        _, reward, terminated, truncated, info = env.step(swingup_probe.swingup_action(info["observation"]))
        total, done = total + reward, terminated or truncated
    env.close()
    assert report["results"]["swingup"][0]["return"] == pytest.approx(total, rel=1e-5)
    # 50 agent steps: 51 - 15 open-loop starts, each a 15-step sum of rewards in [0, 1].
    assert 0 <= report["results"]["swingup"][0]["open_loop_real"] <= 15


def test_probe_callback_logs_r2_next_to_the_returns(tmp_path):
    run_dir = tmp_path / "run"
    train("experiment=smoke", "objective=btrl", f"hydra.run.dir={run_dir}",
          "callbacks.probe={_target_:btrl.probe.Probe,every:200,episodes:1,train_episodes:4}")
    probes = [m for m in read_metrics(run_dir) if any(k.startswith("probe/") for k in m)]
    assert [m["step"] for m in probes] == [400]  # at 200 the replay holds 2 episodes: fewer than train_episodes
    assert {f"probe/{t}/r2" for t in TARGETS} <= set(probes[-1])


def test_bench_repr_quick_runs_end_to_end(tmp_path):
    out, figure = tmp_path / "repr.json", tmp_path / "repr.png"
    proc = python("benchmarks/bench_repr.py", "--quick", "--tasks", "cartpole_swingup", "--variants", "dreamer",
                  "cvrl", "--cache", tmp_path / "data", "--out", out, "--figure", figure, "--jobs", "0",
                  "--controls", "3", timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(out.read_text())
    keys = {(r["variant"], r["background"], r["target"]) for r in report["rows"]}
    for variant in ("dreamer", "cvrl"):
        assert {(variant, "none", t) for t in TARGETS - {"background"}} <= keys
        assert (variant, "builtin", "background") in keys and (variant, "none", "background") not in keys
    natural_state = [r for r in report["rows"] if r["background"] == "builtin" and r["target"] == "state"
                     and not r["variant"].startswith("actions@")]
    assert natural_state and all(set(r["r2_by_video"]) <= set(list_videos("builtin", "eval"))
                                 for r in natural_state)
    assert figure.stat().st_size > 10_000
    assert "| dreamer | cartpole_swingup |" in proc.stdout
    controls = [r for r in report["rows"] if r["variant"] == "actions@3"]
    assert {(r["background"], r["target"], r["feature"]) for r in controls} == {
        (b, t, "actions@3") for b in ("none", "builtin") for t in ("state", "reward")}
    assert all(np.isfinite(r["r2_mean"]) for r in controls)
    assert not (tmp_path / "data" / "repr.partial.jsonl").exists()  # merged into the results file
    assert {r["updates"] for r in report["rows"]} == {3, 0}  # the update count (0: the model-free controls)
    # A second call merges: its rows replace those of the same key, other rows stay (bare --controls: no controls,
    # where the default adds actions@15 and actions@50). The clean frames only, in a worker process (--jobs 1: the
    # pool path, one spawned worker per job; the first call ran its jobs in this process).
    report["rows"].append({**report["rows"][0], "variant": "kept", "r2_mean": 0.5})
    out.write_text(json.dumps(report))
    proc = python("benchmarks/bench_repr.py", "--quick", "--tasks", "cartpole_swingup", "--variants", "dreamer",
                  "--cache", tmp_path / "data", "--out", out, "--figure", figure, "--jobs", "1", "--backgrounds",
                  "none", "--controls", timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    merged = json.loads(out.read_text())
    assert len(merged["rows"]) == len(report["rows"]) and len(merged["meta"]["runs"]) == 2


def test_critic_probe_on_the_smoke_run(cartpole_run, tmp_path):
    """benchmarks/critic_probe.py on a real checkpoint and real episodes: finite readings, longer real sums larger
    (rewards are >= 0), the behaviour's own horizon kept, bad arguments refused (helpers: test_critic_probe.py)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import critic_probe

    out = tmp_path / "critic.json"
    report = critic_probe.main([str(cartpole_run), "--episodes", "1", "--horizons", "3", "8", "--tail", "20",
                                "--every", "5", "--samples", "2", "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(report))
    (r,) = report["results"]
    assert r["starts"] == len(range(0, 51 - 20, 5))  # 50 agent steps + the reset: starts 0, 5, ..., 30
    keys = ("return", "real_return", "critic", "lambda_target", "imagined@3", "real@3", "imagined_bootstrapped@8",
            "real@8")
    assert all(np.isfinite(r[k]) for k in keys) and "critic_distribution_mean" not in r  # dreamer_v1's critic
    assert 0 <= r["real@3"] <= r["real@8"] <= r["real_return"] + 1e-9
    assert report["behavior_horizon"] == 5  # experiment=smoke's
    for bad in (["--tail", "5", "--horizons", "8"], ["--samples", "0"], ["--tail", "60"]):
        with pytest.raises(SystemExit):
            critic_probe.main([str(cartpole_run), "--episodes", "1", *bad])
