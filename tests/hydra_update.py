"""One real Trainer update of an agent that Hydra composes from btrl-train's overrides, on a synthetic batch: what
the tests of every option use to show it trains, without a btrl-train subprocess (seconds of imports, an env and
rendering) per option."""

from __future__ import annotations

import types

import torch


def synthetic_batch(B: int, T: int, action_dim: int = 2) -> dict[str, torch.Tensor]:
    """A replay batch of uint8 frames, actions in [-1, 1], rewards in [0, 1], each sequence starting an episode."""
    g = torch.Generator().manual_seed(1)
    return {"obs": torch.randint(0, 255, (B, T, 64, 64, 3), dtype=torch.uint8, generator=g),
            "action": torch.rand(B, T, action_dim, generator=g) * 2 - 1, "reward": torch.rand(B, T, generator=g),
            "is_first": torch.zeros(B, T, dtype=torch.bool).index_fill_(1, torch.tensor([0]), True)}


def update_once(overrides: list[str], action_dim: int = 2) -> tuple[torch.nn.Module, dict, set[str]]:
    """Compose and validate `overrides` as btrl-train does, build the agent, run one logging Trainer update.

    Returns (agent, the logged scalars, the parts whose parameters changed: "encoder", "rssm", "actor", ...).
    """
    from btrl.config_checks import check_overrides, validate
    from btrl.restore import build_agent
    from btrl.trainer import Trainer

    cfg = check_overrides(overrides)
    validate(cfg)
    torch.manual_seed(0)
    agent = build_agent(cfg, action_dim=action_dim)
    trainer = Trainer(device="cpu", batch_size=cfg.trainer.batch_size, batch_length=cfg.trainer.batch_length,
                      log_every=1)
    trainer.agent = agent
    trainer.optimizers = agent.configure_optimizers()
    trainer.replay = types.SimpleNamespace(sample=lambda b, t: synthetic_batch(b, t, action_dim))
    logged: dict = {}
    trainer.loggers = types.SimpleNamespace(log_scalars=lambda values, step: logged.update(values),
                                            log_image=lambda *a, **k: None)
    before = {n: p.detach().clone() for n, p in agent.named_parameters()}
    trainer.update()
    assert trainer.skipped_updates == 0 and trainer.update_step == 1
    changed = {n.split(".")[1]  # world_model.<part>... / behavior.<part>...
               for n, p in agent.named_parameters() if not torch.equal(before[n], p.detach())}
    return agent, logged, changed
