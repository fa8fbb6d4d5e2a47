"""`btrl-probe RUN_DIR` and the `Probe` callback: linear probes of a world model's latent state.

Both collect episodes (the actor's mode, random actions, or the benchmark's held random actions), fit the
probes of `btrl.analysis.probes` on episodes with the training videos and score them on episodes with the
eval videos. See the README's "Measuring representations".
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from btrl.errors import ConfigError

log = logging.getLogger(__name__)

POLICIES = ("actor", "random", "held")
HORIZONS = (1, 15)
STATE_SEEN_EPISODES = 4  # btrl.analysis.probes fits state_seen only on >= 4 training episodes (two per half)


def held_random_actions(rng: np.random.Generator, action_dim: int, max_hold: int = 20) -> Callable[[], np.ndarray]:
    """The benchmark's exploration policy: a uniform random action held for 1..max_hold steps (uniform).

    Holding moves the system much further through its state space than a fresh random action per step
    (whose pushes average out), e.g. it swings cartpole's pole over the top and back.
    """
    held = {"action": np.zeros(action_dim, np.float32), "left": 0}

    def act() -> np.ndarray:
        if held["left"] == 0:
            held["action"] = rng.uniform(-1, 1, action_dim).astype(np.float32)
            held["left"] = int(rng.integers(1, max_hold + 1))
        held["left"] -= 1
        return held["action"]
    return act


def collect_episodes(env, n: int, policy: str | Callable[[dict], np.ndarray], seed: int,
                     agent: torch.nn.Module | None = None, device: torch.device | str = "cpu", progress: bool = False,
                     should_stop: Callable[[], bool] = lambda: False,
                     actor_obs: str | None = None) -> list[dict[str, np.ndarray]]:
    """`n` episodes of `env` in the replay's format (with `state`, `video`, `frame`).

    policy: 'actor' (the agent's mode, no exploration noise), 'random' (uniform each step), 'held', or a
    function of the env's last info dict (e.g. a scripted controller reading info['observation']).
    actor_obs: an info key the actor reads instead of the observation, e.g. 'clean_obs' (a NaturalBackground
    with clean_obs_in_info): the run's policy acts on the clean frames while the episode records the natural ones.
    Episode i resets with seed + i, so a set of episodes is the same on every call. When `should_stop()`
    turns true (a stop signal during training) the episodes finished so far are returned.
    """
    from tqdm.auto import tqdm

    if not callable(policy) and policy not in POLICIES:
        raise ConfigError(f"unknown probe policy {policy!r}; valid: {', '.join(POLICIES)}")
    if policy == "actor" and agent is None:
        raise ConfigError("policy='actor' needs the agent")
    rng = np.random.default_rng(seed)
    action_dim = int(env.action_space.shape[0])
    episodes = []
    name = policy if isinstance(policy, str) else getattr(policy, "__name__", "scripted")
    for i in tqdm(range(n), desc=f"probe episodes ({name})", disable=not progress, leave=False):
        obs, info = env.reset(seed=seed + i)
        ep = {"obs": [obs], "action": [np.zeros(action_dim, np.float32)], "reward": [0.0], "is_first": [True],
              "is_terminal": [False], "state": [info["observation"]], "video": [info["video"]],
              "frame": [info["frame"]]}
        held = held_random_actions(rng, action_dim) if policy == "held" else None
        state = agent.initial_state(1, device) if agent is not None else None
        done = False
        while not done:
            if should_stop():
                return episodes
            if policy == "actor":
                with torch.no_grad():
                    seen = obs if actor_obs is None else info[actor_obs]
                    action_t, state = agent.act(torch.as_tensor(seen, device=device)[None], state, explore=False)
                action = action_t[0].float().cpu().numpy()
            elif policy == "held":
                action = held()
            elif callable(policy):
                action = np.asarray(policy(info), np.float32)
            else:
                action = rng.uniform(-1, 1, action_dim).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            for key, value in (("obs", obs), ("action", action), ("reward", float(reward)), ("is_first", False),
                               ("is_terminal", bool(terminated)), ("state", info["observation"]),
                               ("video", info["video"]), ("frame", info["frame"])):
                ep[key].append(value)
        episodes.append({"obs": np.stack(ep["obs"]).astype(np.uint8),
                         "action": np.stack(ep["action"]).astype(np.float32),
                         "reward": np.asarray(ep["reward"], np.float32),
                         "is_first": np.asarray(ep["is_first"], bool),
                         "is_terminal": np.asarray(ep["is_terminal"], bool),
                         "state": np.stack(ep["state"]).astype(np.float32),
                         "video": np.asarray(ep["video"], str), "frame": np.asarray(ep["frame"], np.int32)})
    return episodes


def background_spec(env_kwargs: dict[str, Any]) -> tuple | None:
    """What `probe_world_model` needs to score background leakage; None for a clean render."""
    from btrl.envs.backgrounds import get_source

    if str(env_kwargs["background"]) == "none":
        return None
    return (get_source(env_kwargs["background"]), "train", "eval", int(env_kwargs.get("size", 64)),
            float(env_kwargs.get("cache_mb", 512)))


def summary_rows(results: dict[str, dict], prefix: str = "probe") -> dict[str, float]:
    """Scalars `probe/<target>/r2` (mean over the target's dims) for loggers; None values left out."""
    return {f"{prefix}/{target}/r2": r["r2_mean"] for target, r in results.items() if r["r2_mean"] is not None}


def format_table(results_by_policy: dict[str, dict[str, dict]]) -> str:
    """A plain-text table: one row per policy and probe target."""
    lines = [f"{'policy':<8} {'target':<12} {'feature':<10} {'R² mean':>8} {'min':>7} {'dims':>5} "
             f"{'skipped':>7} {'target std (mean)':>18}"]
    for policy, results in results_by_policy.items():
        for target, r in results.items():
            scored = [v for v in r["r2"] if v is not None]
            mean = "n/a" if r["r2_mean"] is None else f"{r['r2_mean']:.3f}"
            low = "n/a" if not scored else f"{min(scored):.3f}"
            lines.append(f"{policy:<8} {target:<12} {r['feature']:<10} {mean:>8} {low:>7} {len(r['r2']):>5} "
                         f"{len(r['skipped']):>7} {np.mean(r['target_std']):>18.3f}")
            if len(r.get("r2_by_group", {})) > 1:  # which footage hides the target
                lines.append(f"{'':<8}   by video: " + ", ".join(f"{video} {v:.3f}"
                                                                for video, v in r["r2_by_group"].items()))
    return "\n".join(lines)


def probe_run(run_dir: str | Path, episodes: int = 10, policies: Sequence[str] = ("actor", "random"),
              horizons: Sequence[int] = HORIZONS, seed: int = 0, device: str = "cpu",
              progress: bool = True) -> dict:
    """Probe a run's checkpoint: per policy, fit on `episodes` train-video episodes, test on as many eval ones."""
    from btrl.analysis.probes import probe_world_model
    from btrl.restore import restore_run

    if episodes < 2:
        raise ConfigError(f"--episodes must be >= 2 (the probe's penalty is cross-validated over episodes), "
                          f"got {episodes}")
    run = restore_run(run_dir, device)
    envs = {"train": run.make_env("train", seed=seed + 20_000), "eval": run.make_env("eval", seed=seed + 30_000)}
    results: dict[str, dict] = {}
    try:
        for policy in policies:
            sets = {split: collect_episodes(env, episodes, policy, seed + 1000 * (split == "eval"), run.agent,
                                            device, progress)
                    for split, env in envs.items()}
            results[policy] = probe_world_model(run.agent.world_model, sets["train"], sets["eval"], horizons,
                                                background_spec(run.env_kwargs))
    finally:
        for env in envs.values():
            env.close()
    report = {"run_dir": str(run.run_dir), "env_step": run.env_step, "task": run.cfg.task.name,
              "background": str(run.cfg.background.source), "episodes": episodes, "horizons": list(horizons),
              "results": results}
    out = Path(run_dir) / "probe.json"
    out.write_text(json.dumps(report, indent=1) + "\n")
    return report


def main(argv: list[str] | None = None) -> None:
    """Console script `btrl-probe RUN_DIR`."""
    parser = argparse.ArgumentParser(prog="btrl-probe", description="Linear probes of a run's latent state: "
                                     "task state, reward and background leakage; writes RUN_DIR/probe.json.")
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                        help="a training run's directory (with .hydra/ and checkpoints/); its latest checkpoint "
                             "is probed")
    parser.add_argument("--episodes", type=int, default=10,
                        help="episodes per split and policy (default 10; state_seen needs at least "
                             f"{STATE_SEEN_EPISODES})")
    parser.add_argument("--policies", nargs="+", default=["actor", "random"], choices=POLICIES,
                        help="who acts in the probed episodes: the run's actor (its mode), uniform random "
                             "actions, or random actions held 1-20 steps (default: actor random)")
    parser.add_argument("--horizons", nargs="+", type=int, default=list(HORIZONS),
                        help="open-loop prior steps k to probe (default 1 15)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the probed episodes: their initial states, videos and random actions "
                             "(default 0)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    args = parser.parse_args(argv)
    import logging

    logging.getLogger("absl").setLevel(logging.ERROR)  # dm_control's deprecation notice on every env
    if 2 <= args.episodes < STATE_SEEN_EPISODES:
        print(f"btrl-probe: note: no state_seen with --episodes {args.episodes}: it fits on half of the training "
              f"episodes and scores on the other half, so it needs at least {STATE_SEEN_EPISODES}", file=sys.stderr)
    try:
        report = probe_run(args.run_dir, args.episodes, args.policies, args.horizons, args.seed, args.device)
    except (ConfigError, ValueError) as error:
        print(f"btrl-probe: error: {error}", file=sys.stderr)
        sys.exit(2)
    print(f"{report['task']}, background {report['background']}, checkpoint at env step {report['env_step']}:")
    print(format_table(report["results"]))
    print(f"written: {Path(args.run_dir) / 'probe.json'}")


class Probe:
    """Callback: every `every` env steps, probes fitted on the replay's newest episodes, tested on eval videos.

    Training set: the newest `train_episodes` episodes of the replay (training videos, the exploring policy);
    test set: `episodes` fresh episodes on the eval env with the actor's mode. Logs `probe/<target>/r2`.
    """

    def __init__(self, every: int = 10_000, episodes: int = 2, train_episodes: int = 8,
                 horizons: Sequence[int] = HORIZONS) -> None:
        for name, value in {"every": every, "episodes": episodes, "train_episodes": train_episodes}.items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"callbacks.probe.{name} must be a positive integer, got {value!r}")
        if train_episodes < 2:
            raise ConfigError(f"callbacks.probe.train_episodes must be >= 2 (the penalty is cross-validated "
                              f"over episodes), got {train_episodes}")
        if train_episodes < STATE_SEEN_EPISODES:  # said once, so a missing probe/state_seen row is not a mystery
            log.info(f"callbacks.probe.train_episodes={train_episodes}: no probe/state_seen (it needs at least "
                     f"{STATE_SEEN_EPISODES} training episodes, half to fit and half to score)")
        self.every, self.episodes, self.train_episodes = every, episodes, train_episodes
        self.horizons = tuple(int(k) for k in horizons)
        self.last: dict[str, float] = {}

    def on_env_step(self, trainer: Any) -> None:
        from btrl.callbacks import crossed

        if crossed(trainer, self.every) and trainer.update_step > 0:
            if trainer.should_stop:  # the signal came before it: the resumed run probes this step
                trainer.owed.add("probe")
            else:
                self.run(trainer)

    def on_resume(self, trainer: Any) -> None:
        if "probe" in trainer.owed:
            trainer.owed.discard("probe")  # run() owes it again if a signal cuts it off once more
            log.info(f"env step {trainer.env_step}: the probe a stop signal cut off, again")
            self.run(trainer)

    def run(self, trainer: Any) -> dict[str, float]:
        """Probe now; returns (and logs) the scalars."""
        from btrl.analysis.probes import probe_world_model
        from btrl.envs.natural import NaturalBackground

        train = [ep for ep in trainer.replay.episodes() if "state" in ep][-self.train_episodes:]
        if len(train) < self.train_episodes:  # early in training: wait until the replay holds enough
            return {}
        test = collect_episodes(trainer.eval_env, self.episodes, "actor", seed=trainer.env_step,
                                agent=trainer.agent, device=trainer.device,
                                should_stop=lambda: trainer.should_stop)
        if len(test) < self.episodes:  # stopped by a signal: no probe now, owed to the resumed run
            trainer.owed.add("probe")
            return {}
        env = trainer.eval_env
        backgrounds = None
        if isinstance(env, NaturalBackground) and "video" in train[0]:
            size = int(test[0]["obs"].shape[1])
            backgrounds = (env.source, "train", env.split, size, env.cache_mb)
        results = probe_world_model(trainer.agent.world_model, train, test, self.horizons, backgrounds)
        self.last = summary_rows(results)
        trainer.loggers.log_scalars(self.last, trainer.env_step)
        return self.last


if __name__ == "__main__":
    main()
