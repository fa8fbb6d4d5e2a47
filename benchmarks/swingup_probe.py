"""Is cartpole's plateau a model that does not know the upright states, or an actor that does not use them?

Restores a cartpole_swingup run (its latest checkpoint) and plays, on its eval env, the agent's evaluation
policy (the mode) and a scripted swing-up (energy pumping, then a PD balance; it returns ≈ 650-740). On both
episodes it reads what the agent believes: the world model's reward along the filtered posterior (summed:
the "predicted return"), the 15-step open-loop reward sums with the actions taken against the real ones,
and the critic's value on the upright steps (pole within 60°) against the others. A model that predicts the
swing-up's return but an agent that keeps to the plateau points at the behaviour learner; a model that
predicts a small fraction of it, with a critic that values upright and hanging states alike, points at
exploration: the replay never held the upright states (the learn check prints the replay's upright share).
For a dreamer_v3 actor it also prints where its pre-tanh mean μ sits on each episode (percentiles, and the
share of steps whose mean tanh μ is at the bound, > 0.99): at |μ| ≈ 3.7 tanh' ≈ 0.002, and the return can no
longer move the mean.

  python benchmarks/swingup_probe.py runs/lc_v3_clean/dreamer_dreamer_v3_none_s0
  python benchmarks/swingup_probe.py <run> --episodes 3 --json out.json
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

from btrl.behavior.dreamer_v3 import BoundedNormalActor  # noqa: E402

HORIZON = 15  # the imagination horizon of both behaviours
UPRIGHT_COS = 0.5  # within 60° of upright


def swingup_action(observation: np.ndarray) -> np.ndarray:
    """Scripted swing-up from cartpole's observation (cart x, cos θ, sin θ, cart velocity, θ'), θ = 0 upright.

    Pumps energy (push against the pole's swing) while keeping the cart inside ±1.2, balances with a PD
    law once the pole is within ~25° of upright.
    """
    x, cos, sin, x_dot, theta_dot = (float(v) for v in observation[:5])
    if cos > 0.9:
        u = 10.0 * np.arctan2(sin, cos) + 2.0 * theta_dot + 0.5 * x + 1.0 * x_dot
    elif abs(x) < 1.2:
        u = -np.sign(theta_dot * cos)
    else:
        u = -0.5 * np.sign(x)
    return np.array([np.clip(u, -1.0, 1.0)], np.float32)


@torch.no_grad()
def beliefs(run, episode: dict[str, np.ndarray]) -> dict[str, float]:
    """What the world model and critic make of one episode (see the module docstring)."""
    from btrl.analysis.probes import latent_features

    world_model, behavior = run.agent.world_model, run.agent.behavior
    feats = latent_features(world_model, [episode], horizons=tuple(range(1, HORIZON + 1)))
    post = torch.as_tensor(feats["posterior"][0])  # (L, F)
    predicted = world_model.reward(post).float().numpy()  # (L,)
    value = behavior.critic(post).float().numpy()  # (L,)
    reward, length = episode["reward"], len(episode["reward"])
    starts = length - HORIZON
    open_loop = sum(world_model.reward(torch.as_tensor(feats[f"prior@{k}"][0][:starts])).float().numpy()
                    for k in range(1, HORIZON + 1))  # (starts,): Σ_k r̂ of the prior k steps after each start
    real = np.array([reward[t + 1:t + HORIZON + 1].sum() for t in range(starts)])
    upright = episode["state"][:, 1] > UPRIGHT_COS
    actor = {}
    if isinstance(behavior.actor, BoundedNormalActor):  # dreamer_v3: where its pre-tanh mean μ sits (tanh' there)
        raw_mean = behavior.actor(post)[0].float().numpy().ravel()  # (L·A,)
        actor = {"pre_tanh_mean_percentiles": dict(zip(("p5", "p25", "p50", "p75", "p95"),
                                                       np.percentile(raw_mean, [5, 25, 50, 75, 95]).round(3).tolist())),
                 "saturated_share": float((np.abs(np.tanh(raw_mean)) > 0.99).mean())}
    return {"return": float(reward.sum()), "predicted_return": float(predicted[1:].sum()),
            "reward_mae": float(np.abs(predicted[1:] - reward[1:]).mean()),
            "open_loop_real": float(real.mean()), "open_loop_predicted": float(open_loop.mean()),
            "open_loop_corr": float(np.corrcoef(real, open_loop)[0, 1]) if real.std() > 0 else float("nan"),
            "upright_share": float(upright.mean()),
            "value_upright": float(value[upright].mean()) if upright.any() else float("nan"),
            "value_other": float(value[~upright].mean()) if (~upright).any() else float("nan"), **actor}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a cartpole_swingup run directory")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per policy (eval-env seeds 0, 1, ...)")
    parser.add_argument("--json", type=Path, default=None, help="default: <run_dir>/swingup_probe.json")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    from btrl.errors import ConfigError
    from btrl.restore import restore_run

    torch.set_num_threads(args.threads)
    try:
        run = restore_run(args.run_dir)
    except ConfigError as e:
        parser.error(str(e))
    if run.cfg.task.name != "cartpole_swingup":
        parser.error(f"{args.run_dir} is a {run.cfg.task.name} run: the scripted swing-up is cartpole_swingup's")
    print(f"{args.run_dir} at env step {run.env_step}")
    print(f"{'policy':8s} {'seed':>4s} {'return':>7s} {'predicted':>9s} {'reward MAE':>10s} "
          f"{'15-step real / pred (corr)':>27s} {'upright':>7s} {'value upright / other':>22s}")
    from btrl.probe import collect_episodes

    env = run.make_env("eval", 0)
    episodes = {"agent": collect_episodes(env, args.episodes, "actor", 0, agent=run.agent),  # eval seeds 0, 1, ...
                "swingup": collect_episodes(env, args.episodes, lambda info: swingup_action(info["observation"]), 0)}
    env.close()
    results: dict[str, list[dict]] = {"agent": [], "swingup": []}
    for seed in range(args.episodes):
        for policy in results:
            r = {"seed": seed, **beliefs(run, episodes[policy][seed])}
            results[policy].append(r)
            mu = r.get("pre_tanh_mean_percentiles")
            mu_text = "" if mu is None else (f"  pre-tanh mean p5/p50/p95 {mu['p5']:.2f} / {mu['p50']:.2f} / "
                                              f"{mu['p95']:.2f}, at the bound {r['saturated_share']:.0%}")
            print(f"{policy:8s} {seed:4d} {r['return']:7.1f} {r['predicted_return']:9.1f} {r['reward_mae']:10.3f} "
                  f"{r['open_loop_real']:9.2f} / {r['open_loop_predicted']:5.2f} ({r['open_loop_corr']:5.2f}) "
                  f"{r['upright_share']:7.0%} {r['value_upright']:10.2f} / {r['value_other']:6.2f}{mu_text}",
                  flush=True)
    report = {"run_dir": str(args.run_dir), "env_step": run.env_step, "horizon": HORIZON, "results": results}
    path = args.json or args.run_dir / "swingup_probe.json"
    path.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {path}")
    return report


if __name__ == "__main__":
    main()
