"""The agent: a world model (with its representation objective) plus a behaviour learner.

Lightning-style: the agent says which optimizers it wants and computes losses; the Trainer does
backward, clipping and optimizer steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from btrl.behavior import ActorCritic
from btrl.errors import ConfigError


@dataclass
class OptimizerSpec:
    """One optimizer, the parameters it owns and their gradient-norm clip."""

    optimizer: torch.optim.Optimizer
    params: list[nn.Parameter]
    clip: float
    # Learning rate at the first and at the last update of the run: the Trainer anneals linearly between the
    # two (`lr_end` None: constant). PPO's implementations anneal the policy's rate this way.
    lr: float | None = None
    lr_end: float | None = None


class Agent(nn.Module):
    """World model + actor-critic; `training_step` returns one loss per optimizer."""

    def __init__(self, world_model: nn.Module, behavior: ActorCritic, model_lr: float = 6e-4,
                 actor_lr: float = 8e-5, critic_lr: float = 8e-5, actor_lr_end: float | None = None,
                 adam_eps: float = 1e-7,
                 grad_clip: float = 100.0, expl_noise: float = 0.3, noise_color: float = 0.0,
                 compile: bool = False, compile_mode: str | None = None,
                 model_eps: float | None = None, actor_eps: float | None = None, critic_eps: float | None = None,
                 model_clip: float | None = None, actor_clip: float | None = None,
                 critic_clip: float | None = None):
        super().__init__()
        for name, value in {"agent.model_lr": model_lr, "agent.actor_lr": actor_lr,
                            "agent.critic_lr": critic_lr, "agent.grad_clip": grad_clip}.items():
            if not value > 0:
                raise ConfigError(f"{name} must be positive, got {value}")
        own = {"eps": {"model": model_eps, "actor": actor_eps, "critic": critic_eps},
               "clip": {"model": model_clip, "actor": actor_clip, "critic": critic_clip}}
        for kind, values in own.items():
            for part, value in values.items():
                if value is not None and not value > 0:
                    shared = "agent.adam_eps" if kind == "eps" else "agent.grad_clip"
                    raise ConfigError(f"agent.{part}_{kind} must be positive or null (the shared {shared}), "
                                      f"got {value}")
        if actor_lr_end is not None and not actor_lr_end > 0:
            raise ConfigError(f"agent.actor_lr_end must be positive or null (a constant rate), got {actor_lr_end}")
        if expl_noise < 0:
            raise ConfigError(f"agent.expl_noise must be >= 0, got {expl_noise}")
        if not 0 <= noise_color <= 2:
            raise ConfigError(f"agent.noise_color must lie in [0, 2] (0 white, 1 pink, 2 red), got {noise_color}")
        self.world_model = world_model
        self.behavior = behavior
        self.lrs = {"model": model_lr, "actor": actor_lr, "critic": critic_lr}
        # The actor's rate annealed linearly to this by the last update (None: constant), tried against a fast
        # actor's late swings between good and bad policies; measured, it did not stop them (README, learn check).
        self.lr_ends = {"actor": None if actor_lr_end is None else float(actor_lr_end)}
        self.adam_eps, self.grad_clip, self.expl_noise = adam_eps, grad_clip, expl_noise
        # Each optimizer's own Adam eps and gradient-norm clip, the shared ones where unset (null): DreamerV3
        # (2023) gives the world model eps 1e-8 and clip 1000, the actor and critic 1e-5 and 100.
        self.eps = {k: float(adam_eps if v is None else v) for k, v in own["eps"].items()}
        self.clips = {k: float(grad_clip if v is None else v) for k, v in own["clip"].items()}
        # β of the collection noise's spectrum (btrl.noise); the Collector draws it, since it knows the episodes.
        self.noise_color = float(noise_color)
        self.imagination_starts = None  # the last training_step's posterior states (detached)
        self.replay_reward = None  # and the rewards replayed with them (B, T)
        if compile:
            self.compile_steps(compile_mode)

    def compile_steps(self, mode: str | None = None) -> None:
        """torch.compile the update's per-step functions: the RSSM filter step and the imagination step.

        Each is one small graph reused every step, so compiling takes seconds, not the minutes of the
        unrolled loss; a failed compilation (forward or backward) warns once and runs eagerly. `mode` is
        torch.compile's; only the default (None) is tested: CUDA graphs (reduce-overhead) never ran here.
        """
        self.world_model.rssm.compile_steps(True, mode)
        self.behavior.compile_steps(True, mode)

    def configure_optimizers(self) -> dict[str, OptimizerSpec]:
        """Adam for the world model (objective networks included), the actor and the critic, each its own eps and clip.

        The fused kernel where torch has one for the parameters' device (CPU, CUDA): the same update rule in
        one pass over all parameters, 3x faster than the default on this CPU at experiment=cpu sizes.
        """
        groups = {"model": self.world_model, "actor": self.behavior.actor, "critic": self.behavior.critic}
        specs = {}
        for name, module in groups.items():
            params = list(module.parameters())
            fused = all(p.device.type in ("cpu", "cuda") and p.dtype.is_floating_point for p in params)
            optimizer = torch.optim.Adam(params, lr=self.lrs[name], eps=self.eps[name], fused=fused or None)
            specs[name] = OptimizerSpec(optimizer, params, self.clips[name], self.lrs[name], self.lr_ends.get(name))
        return specs

    def training_step(self, batch: dict[str, Tensor], diagnostics: bool = False
                      ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Losses keyed like `configure_optimizers()`, and detached metrics."""
        model_loss, metrics, post = self.world_model.loss(batch, diagnostics=diagnostics)
        # Kept for behavior_step: further actor-critic updates imagine again from these starts.
        self.imagination_starts = post.detach()
        self.replay_reward = batch["reward"]
        behavior_losses, behavior_metrics = self.behavior_step()
        metrics.update(behavior_metrics)
        return {"model": model_loss, **behavior_losses}, metrics

    def behavior_step(self) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Actor and critic losses from a fresh imagination from the last `training_step`'s posterior states.

        The Trainer calls it `trainer.behavior_updates - 1` more times per world-model update: each call draws
        new imagined rollouts (state and action samples), so the actor-critic learns more per batch while the
        world model, which costs 4/5 of an update at experiment=cpu, trains once.
        """
        if self.imagination_starts is None:
            raise RuntimeError("Agent.behavior_step needs the posterior states of a training_step first")
        actor_loss, critic_loss, metrics = self.behavior.loss(self.world_model, self.imagination_starts,
                                                              self.replay_reward)
        metrics["loss/actor"] = actor_loss.detach()
        metrics["loss/critic"] = critic_loss.detach()
        return {"actor": actor_loss, "critic": critic_loss}, metrics

    @torch.no_grad()
    def initial_state(self, batch_size: int, device: torch.device) -> tuple:
        """Recurrent state of the policy before an episode's first observation."""
        zeros = torch.zeros(batch_size, self.world_model.action_dim, device=device)
        return self.world_model.rssm.initial(batch_size, device=device), zeros

    @torch.no_grad()
    def act(self, obs: Tensor, state: tuple, explore: bool, draws: Tensor | None = None) -> tuple[Tensor, tuple]:
        """Action for uint8 obs (N, H, W, 3) given the previous (latent, action); returns the new state.

        draws (N, 2A): the standard-normal draws of an exploring action (the policy's sample, then the
        additive noise), e.g. coloured noise from the Collector; None: fresh white draws.
        """
        latent, prev_action = state
        embed = self.world_model.encoder(self.world_model.preprocess(obs))  # (N, E)
        latent, _ = self.world_model.rssm.obs_step(latent, prev_action, embed)
        feat = self.world_model.rssm.get_feat(latent)
        action = self.behavior.act(feat, explore=explore, noise=self.expl_noise, draws=draws)  # (N, A)
        return action, (latent, action)
