"""Is the critic wrong, or the imagination it learns from? Both, against what the agent's own episodes paid.

Restores a run (its latest checkpoint) and plays its evaluation policy on the eval env. From the filtered
posterior state at every `--every`-th step that has `--tail` steps ahead of it, it imagines `--samples`
rollouts with the behaviour's own actor and reads, averaged over those starts:

- `critic`: v(s_t), and for a critic with symlog two-hot bins also its distribution's mean Σ p · symexp(b)
  (what `behavior.critic_twohot=symexp` would predict; their gap is Jensen's);
- `lambda_target`: the λ-return over the behaviour's horizon, the critic's training target from s_t;
- per horizon H: the imagined discounted reward sum Σ_{k<H} γ^k r̂ against the real one over the same
  steps, and the imagined sum bootstrapped with γ^H v(s_H);
- `real_return`: the real discounted return to the episode's end (γ^tail of it is cut off at most).

A critic equal to its λ-target but below the real return, with imagined sums that fall behind the real ones as
H grows, says the critic learns faithfully from an imagination that undervalues what lies ahead; a critic
away from its own target says the critic lags.

  python benchmarks/critic_probe.py runs/lc_v3_lr_end/dreamer_dreamer_v3_none_s2
  python benchmarks/critic_probe.py <run> --episodes 3 --horizons 15 50 100 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402,F401  (this checkout's src first on sys.path)
import numpy as np  # noqa: E402
import torch  # noqa: E402

from btrl.behavior.actor_critic import lambda_return  # noqa: E402
from btrl.behavior.dreamer_v3 import TwoHotCritic  # noqa: E402
from btrl.networks import symexp  # noqa: E402


def discounted_to_go(reward: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_{t+1} + γ G_{t+1} (L,), 0 at the last step; reward[t] is paid on arriving at t."""
    to_go = np.zeros(len(reward))
    for t in range(len(reward) - 2, -1, -1):
        to_go[t] = reward[t + 1] + gamma * to_go[t + 1]
    return to_go


def real_sums(reward: np.ndarray, starts: np.ndarray, horizon: int, gamma: float) -> np.ndarray:
    """Σ_{k<H} γ^k r_{t+1+k} for each start t (n,); every start must have `horizon` steps ahead."""
    if len(starts) and starts.max() + horizon >= len(reward):
        raise ValueError(f"a start has fewer than {horizon} steps ahead in an episode of {len(reward)}")
    weights = gamma ** np.arange(horizon)
    return np.array([weights @ reward[t + 1:t + 1 + horizon] for t in starts])


@torch.no_grad()
def critic_beliefs(world_model: torch.nn.Module, behavior: torch.nn.Module, episode: dict[str, np.ndarray],
                   horizons: tuple[int, ...], tail: int, every: int, samples: int) -> dict[str, float]:
    """The module docstring's readings for one episode (floats, averaged over starts and samples)."""
    reward, gamma = np.asarray(episode["reward"], np.float64), float(behavior.gamma)
    starts = np.arange(0, len(reward) - tail, every)
    if not len(starts):
        raise ValueError(f"an episode of {len(reward)} steps has none with {tail} steps ahead (--tail)")
    obs = torch.as_tensor(episode["obs"])[None]  # (1, L, H, W, 3) uint8
    embed = torch.cat([world_model.encode(chunk) for chunk in obs.split(128, dim=1)], 1)  # (1, L, E)
    post, _ = world_model.rssm.observe(embed, torch.as_tensor(episode["action"])[None],
                                       torch.as_tensor(episode["is_first"])[None], sample=False)  # mean states
    start = post[0][torch.as_tensor(starts)]._map(lambda x: x.repeat_interleave(samples, 0))  # (n·S, ...)
    out = {"return": float(reward.sum()), "starts": len(starts),
           "real_return": float(discounted_to_go(reward, gamma)[starts].mean()),
           "critic": float(behavior.critic(start.feat).float().mean())}
    if isinstance(behavior.critic, TwoHotCritic) and behavior.critic.twohot == "symlog":
        probs = behavior.critic.logits(start.feat).softmax(-1)  # (n·S, K)
        out["critic_distribution_mean"] = float((probs * symexp(behavior.critic.bins)).sum(-1).mean())
    own_horizon = behavior.horizon
    try:
        for horizon in sorted({own_horizon, *horizons}):
            behavior.horizon = horizon  # imagine() rolls out behavior.horizon steps
            feat = behavior.imagine(world_model.rssm, start)[0]  # (H+1, n·S, F)
            rewards = world_model.reward(feat[1:]).float()  # (H, n·S)
            values = behavior.critic(feat).float()  # (H+1, n·S)
            if horizon == own_horizon:
                target = lambda_return(rewards, values[1:], torch.full_like(rewards, gamma), values[-1],
                                       behavior.lambda_)
                out["lambda_target"] = float(target[0].mean())
            if horizon in horizons:
                weights = gamma ** torch.arange(horizon, dtype=torch.float32)[:, None]  # (H, 1)
                imagined = (weights * rewards).sum(0)  # (n·S,)
                out[f"imagined@{horizon}"] = float(imagined.mean())
                out[f"imagined_bootstrapped@{horizon}"] = float((imagined + gamma ** horizon * values[-1]).mean())
                out[f"real@{horizon}"] = float(real_sums(reward, starts, horizon, gamma).mean())
    finally:
        behavior.horizon = own_horizon
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a run directory with a checkpoint")
    parser.add_argument("--episodes", type=int, default=2, help="evaluation-policy episodes (eval seeds 0, 1, ...)")
    parser.add_argument("--horizons", type=int, nargs="+", default=[15, 50, 100], help="imagination horizons H")
    parser.add_argument("--tail", type=int, default=300, help="steps a start needs ahead of it (≥ every H)")
    parser.add_argument("--every", type=int, default=10, help="a start every this many steps")
    parser.add_argument("--samples", type=int, default=8, help="imagined rollouts per start")
    parser.add_argument("--seed", type=int, default=0, help="torch's seed for the imagined samples")
    parser.add_argument("--json", type=Path, default=None, help="default: <run_dir>/critic_probe.json")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if min(args.episodes, args.every, args.samples, *args.horizons) < 1:
        parser.error("--episodes, --every, --samples and --horizons must be positive")
    if max(args.horizons) > args.tail:
        parser.error(f"--tail ({args.tail}) must be at least the longest horizon ({max(args.horizons)})")
    from btrl.errors import ConfigError
    from btrl.probe import collect_episodes
    from btrl.restore import restore_run

    torch.set_num_threads(args.threads)
    try:
        run = restore_run(args.run_dir)
    except ConfigError as e:
        parser.error(str(e))
    env = run.make_env("eval", 0)
    episodes = collect_episodes(env, args.episodes, "actor", 0, agent=run.agent)
    env.close()
    torch.manual_seed(args.seed)
    world_model, behavior = run.agent.world_model, run.agent.behavior
    print(f"{args.run_dir} at env step {run.env_step}: γ = {behavior.gamma}, behaviour horizon {behavior.horizon}")
    results = []
    for seed, episode in enumerate(episodes):
        try:
            r = {"seed": seed, **critic_beliefs(world_model, behavior, episode, tuple(args.horizons), args.tail,
                                                args.every, args.samples)}
        except ValueError as e:
            parser.error(str(e))
        results.append(r)
        dist = r.get("critic_distribution_mean")
        spread = "" if dist is None else f" (its distribution's mean {dist:.2f})"
        print(f"episode {seed}: return {r['return']:.1f}; over {r['starts']} starts: real return "
              f"{r['real_return']:.2f}, critic {r['critic']:.2f}{spread}, λ-target {r['lambda_target']:.2f}",
              flush=True)
        for h in args.horizons:
            print(f"  H = {h:3d}: imagined {r[f'imagined@{h}']:6.2f} vs real {r[f'real@{h}']:6.2f}; "
                  f"bootstrapped {r[f'imagined_bootstrapped@{h}']:6.2f}", flush=True)
    report = {"run_dir": str(args.run_dir), "env_step": run.env_step, "gamma": float(behavior.gamma),
              "behavior_horizon": behavior.horizon, "tail": args.tail, "every": args.every,
              "samples": args.samples, "results": results}
    path = args.json or args.run_dir / "critic_probe.json"
    path.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {path}")
    return report


if __name__ == "__main__":
    main()
