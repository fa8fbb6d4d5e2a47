"""Per-optimiser Adam eps and gradient clip (`agent.{model,actor,critic}_{eps,clip}`), null = the shared ones."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from test_behavior import _tiny_agent
from test_schedule import _BatchReplay, _Loggers

from btrl.agent import Agent
from btrl.config_checks import validate
from btrl.errors import ConfigError
from btrl.train import precheck
from btrl.trainer import Trainer

CONF = Path(__file__).resolve().parents[1] / "conf"
EXPERIMENTS = sorted(p.stem for p in (CONF / "experiment").glob("*.yaml"))
PARTS = ("model", "actor", "critic")
# DreamerV3 (Hafner et al. 2023): the world model's eps and clip, and the actor's and critic's.
V3 = {"model_lr": 1e-4, "actor_lr": 3e-5, "critic_lr": 3e-5, "model_eps": 1e-8, "actor_eps": 1e-5,
      "critic_eps": 1e-5, "model_clip": 1000.0, "actor_clip": 100.0, "critic_clip": 100.0}


def _agent(**kwargs) -> Agent:
    tiny = _tiny_agent()
    return Agent(tiny.world_model, tiny.behavior, **kwargs)


def _settings(specs) -> dict[str, tuple[float, float, float]]:
    """name -> (lr, eps, clip) as the optimizers and their specs hold them."""
    return {name: (spec.optimizer.param_groups[0]["lr"], spec.optimizer.param_groups[0]["eps"], spec.clip)
            for name, spec in specs.items()}


def test_unset_eps_and_clip_are_the_shared_ones():
    settings = _settings(_agent(adam_eps=3e-6, grad_clip=7.0).configure_optimizers())
    assert {name: s[1:] for name, s in settings.items()} == {name: (3e-6, 7.0) for name in PARTS}


def test_each_optimizer_gets_its_own_eps_and_clip_when_set():
    settings = _settings(_agent(**V3).configure_optimizers())
    assert settings == {"model": (1e-4, 1e-8, 1000.0), "actor": (3e-5, 1e-5, 100.0), "critic": (3e-5, 1e-5, 100.0)}
    # One set, the others fall back to the shared values.
    settings = _settings(_agent(adam_eps=1e-7, grad_clip=100.0, critic_eps=1e-5, actor_clip=5.0)
                         .configure_optimizers())
    assert {name: s[1:] for name, s in settings.items()} == {"model": (1e-7, 100.0), "actor": (1e-7, 5.0),
                                                             "critic": (1e-5, 100.0)}


# The presets that set DreamerV3's per-optimiser values on purpose (tested below).
V3_OPTIMIZER_EXPERIMENTS = ("dreamer_v3", "r2dreamer")


@pytest.mark.parametrize("experiment", [None, *(e for e in EXPERIMENTS if e not in V3_OPTIMIZER_EXPERIMENTS)])
def test_every_config_builds_the_same_optimizers_as_the_shared_keys(experiment):
    """The new keys default to null, so every config keeps one eps and one clip: today's optimisers."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3", job_name="test_optimizer_options"):
        cfg = compose(config_name="config", overrides=[f"experiment={experiment}"] if experiment else [])
    assert all(cfg.agent[f"{part}_{kind}"] is None for part in PARTS for kind in ("eps", "clip"))
    tiny = _tiny_agent()
    agent = instantiate(cfg.agent, compile=False)(world_model=tiny.world_model, behavior=tiny.behavior)
    a = cfg.agent
    assert _settings(agent.configure_optimizers()) == {
        name: (pytest.approx(a[f"{name}_lr"]), a.adam_eps, a.grad_clip) for name in PARTS}


@pytest.mark.parametrize("experiment", V3_OPTIMIZER_EXPERIMENTS)
def test_the_dreamer_v3_presets_build_the_2023_optimizers(experiment):
    """experiment=dreamer_v3 and r2dreamer: model 1e-4 / eps 1e-8 / clip 1000, actor and critic 3e-5 / 1e-5 / 100."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3", job_name="test_optimizer_options"):
        cfg = compose(config_name="config", overrides=[f"experiment={experiment}"])
    validate(cfg)
    tiny = _tiny_agent()
    agent = instantiate(cfg.agent, compile=False)(world_model=tiny.world_model, behavior=tiny.behavior)
    assert _settings(agent.configure_optimizers()) == {
        "model": (1e-4, 1e-8, 1000.0), "actor": (3e-5, 1e-5, 100.0), "critic": (3e-5, 1e-5, 100.0)}
    assert cfg.agent.expl_noise == 0  # DreamerV3 collects plain policy samples


def test_dreamer_v3_values_compose_from_the_command_line():
    overrides = [f"agent.{k}={v}" for k, v in V3.items()]
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3", job_name="test_optimizer_options"):
        cfg = compose(config_name="config", overrides=["experiment=smoke", *overrides])
    validate(cfg)
    tiny = _tiny_agent()
    agent = instantiate(cfg.agent, compile=False)(world_model=tiny.world_model, behavior=tiny.behavior)
    assert _settings(agent.configure_optimizers()) == {
        "model": (1e-4, 1e-8, 1000.0), "actor": (3e-5, 1e-5, 100.0), "critic": (3e-5, 1e-5, 100.0)}


def _trainer(**agent_kwargs) -> Trainer:
    agent = _agent(**agent_kwargs)
    trainer = Trainer(device="cpu", steps=1200, prefill=1000, train_every=100, train_ratio=0.01,
                      batch_size=2, batch_length=4)
    trainer.agent, trainer.replay, trainer.loggers = agent, _BatchReplay(), _Loggers()
    trainer.optimizers = agent.configure_optimizers()
    return trainer


def _grad_norm(params) -> float:
    return float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params if p.grad is not None])))


def test_the_trainer_clips_a_huge_gradient_at_each_optimizers_own_value():
    clips = {"model": 1000.0, "actor": 100.0, "critic": 3.0}
    trainer = _trainer(grad_clip=50.0, model_clip=1000.0, actor_clip=100.0, critic_clip=3.0)
    # Every element's gradient is 1e6: a norm of 1e6·sqrt(#params), far above every clip.
    losses = {name: 1e6 * sum(p.sum() for p in spec.params) for name, spec in trainer.optimizers.items()}
    norms, finite, _ = trainer._step(losses)
    assert bool(finite)
    for name, spec in trainer.optimizers.items():
        size = sum(p.numel() for p in spec.params)
        assert float(norms[name]) == pytest.approx(1e6 * size ** 0.5, rel=1e-4)  # logged: the norm before clipping
        assert _grad_norm(spec.params) == pytest.approx(clips[name], rel=1e-4), name  # stepped: the clipped one


def test_an_update_clips_the_real_losses_at_each_optimizers_value():
    """One full `Trainer.update` (real losses) with clips far below its gradients: each ends at its own."""
    clips = {"model": 1e-3, "actor": 2e-3, "critic": 4e-3}
    trainer = _trainer(**{f"{name}_clip": clip for name, clip in clips.items()})
    metrics = trainer.update()
    for name, spec in trainer.optimizers.items():
        assert float(metrics[f"grad_norm/{name}"]) > 10 * clips[name]
        assert _grad_norm(spec.params) == pytest.approx(clips[name], rel=1e-4), name


@pytest.mark.parametrize("key", [f"{part}_{kind}" for part in PARTS for kind in ("eps", "clip")])
@pytest.mark.parametrize("bad, shown", [("0", "0"), ("-1e-5", "-1e-05"), ("abc", "'abc'")])
def test_a_bad_value_fails_in_one_line(key, bad, shown):
    with pytest.raises(ConfigError, match=rf"^agent\.{key} must be a positive number, got {shown}$") as info:
        precheck(["experiment=smoke", f"agent.{key}={bad}"])
    assert "\n" not in str(info.value)
    precheck(["experiment=smoke", f"agent.{key}=null"])  # null: the shared value


@pytest.mark.parametrize("key", [f"{part}_{kind}" for part in PARTS for kind in ("eps", "clip")])
def test_the_agent_refuses_a_bad_value_itself(key):
    shared = "agent.adam_eps" if key.endswith("eps") else "agent.grad_clip"
    with pytest.raises(ConfigError, match=rf"agent\.{key} must be positive or null \(the shared {shared}\), got 0"):
        _agent(**{key: 0})
