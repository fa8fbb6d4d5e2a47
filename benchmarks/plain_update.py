"""The full update (world model + actor + critic) written the plain way: the in-run baseline of bench_all.

It reuses btrl's modules and weights (so it learns exactly what btrl learns; tests/test_fast_path.py checks the
losses agree) but computes the losses as a straightforward port would. What differs from btrl's fast path:

- layout: images and convolution weights are NCHW (`contiguous_format`); btrl keeps them channels_last.
- filtering: `rssm.obs_step` called once per time step, so the action and embedding columns of the RSSM's
  input layers are multiplied in every step (btrl does one matmul each for the whole sequence), and the
  per-step states are collected in lists and `torch.stack`ed.
- imagination: `actor(feat).rsample()` then `rssm.img_step` per step, lists and `torch.stack`, eager (btrl
  can compile the imagination step: `ActorCritic(compile=True)`).
- float32, eager, `torch.backends` defaults, no autocast, no torch.compile anywhere.
- optimizers: `torch.optim.Adam` with its defaults (btrl's Agent asks for the fused CPU/CUDA kernel).

The same in both: the loss formulas, one backward over the summed losses, clipping per optimizer, Adam
(what btrl's Trainer.update does), and the order in which random numbers are drawn.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import torch
from torch import Tensor

from btrl.behavior.actor_critic import frozen, lambda_return
from btrl.objectives.reconstruction import ReconstructionObjective
from btrl.world_model.rssm import RSSMState

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def plain_copy(agent: torch.nn.Module) -> torch.nn.Module:
    """A copy of `agent` with NCHW (contiguous) convolution weights: what the plain functions expect."""
    plain = copy.deepcopy(agent)
    for p in plain.parameters():
        p.data = p.data.contiguous()
    return plain


def _decode_nchw(decoder: torch.nn.Module, feat: Tensor) -> Tensor:
    """ConvDecoder's computation on NCHW tensors: feat (N, F) -> (N, C, H, W)."""
    x = decoder.fc(feat)  # (N, 32d)
    return decoder.net(x.reshape(x.shape[0], -1, 1, 1))


def world_model_losses(wm: torch.nn.Module, batch: dict[str, Tensor]) -> tuple[Tensor, RSSMState]:
    """The world-model loss of WorldModel.loss, computed plainly -> (loss, posterior states (B, T, ...))."""
    obs = batch["obs"].permute(0, 1, 4, 2, 3).contiguous().float() / 255 - 0.5  # (B, T, C, H, W), NCHW
    B, T = obs.shape[:2]
    embed = wm.encoder.net(obs.reshape(B * T, *obs.shape[2:])).reshape(B, T, -1)  # (B, T, E)
    state = wm.rssm.initial(B)
    posts, priors = [], []
    for t in range(T):
        post, prior = wm.rssm.obs_step(state, batch["action"][:, t], embed[:, t], batch["is_first"][:, t])
        posts.append(post)
        priors.append(prior)
        state = post
    post, prior = RSSMState.stack(posts, 1), RSSMState.stack(priors, 1)
    feat = post.feat  # (B, T, F)
    if isinstance(wm.objective, ReconstructionObjective):
        mean = _decode_nchw(wm.objective.decoder, feat.reshape(B * T, -1)).reshape(obs.shape)
        objective = 0.5 * (obs - mean).pow(2).sum((2, 3, 4)).mean() + _HALF_LOG_2PI * mean[0, 0].numel()
    else:  # CVRL and BTRL: their objectives are MLPs and matmuls with nothing layout-dependent
        objective, _ = wm.objective.loss(obs, embed, post, prior)
    reward = 0.5 * (batch["reward"] - wm.reward(feat)).pow(2).mean() + _HALF_LOG_2PI
    kl, _ = wm.rssm.kl_loss(post, prior, wm.free_nats, wm.kl_balance, wm.free_nats_mode)
    terms = {"objective": objective, "reward": reward, "kl": kl}
    return sum(wm.scales[k] * v for k, v in terms.items()), post


def behavior_losses(behavior: torch.nn.Module, wm: torch.nn.Module, post: RSSMState) -> tuple[Tensor, Tensor]:
    """ActorCritic.loss computed plainly: imagine step by step -> (actor loss, critic loss)."""
    state = post.detach().reshape(-1)  # (N, ...)
    with frozen(wm, behavior.critic):
        states = [state]
        for _ in range(behavior.horizon):
            action = behavior.actor(state.feat).rsample()  # (N, A)
            state = wm.rssm.img_step(state, action)
            states.append(state)
        feat = RSSMState.stack(states, 0).feat  # (H+1, N, F)
        reward = wm.reward(feat[1:])  # (H, N)
        value = behavior.critic(feat[1:])  # (H, N)
    discount = torch.full_like(reward, behavior.gamma)
    returns = lambda_return(reward, value, discount, value[-1], behavior.lambda_)
    weight = torch.cumprod(torch.cat([torch.ones_like(discount[:1]), discount[:-1]]), 0)
    actor_loss = -(weight * returns).mean()
    value_pred = behavior.critic(feat[:-1].detach())
    critic_loss = 0.5 * (weight * (value_pred - returns.detach()) ** 2).mean()
    return actor_loss, critic_loss


def plain_losses(agent: torch.nn.Module, batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """{'model', 'actor', 'critic'} losses, as Agent.training_step returns them."""
    model_loss, post = world_model_losses(agent.world_model, batch)
    actor_loss, critic_loss = behavior_losses(agent.behavior, agent.world_model, post)
    return {"model": model_loss, "actor": actor_loss, "critic": critic_loss}


def plain_optimizers(agent: torch.nn.Module) -> dict:
    """The agent's optimizer groups, each with a default (unfused) Adam of the agent's learning rates."""
    specs = agent.configure_optimizers()
    for spec in specs.values():
        group = spec.optimizer.param_groups[0]
        spec.optimizer = torch.optim.Adam(spec.params, lr=group["lr"], eps=group["eps"])
    return specs


def make_update(agent: torch.nn.Module, batch: dict[str, Tensor],
                losses_fn: Callable[[torch.nn.Module, dict[str, Tensor]], dict[str, Tensor]] | None = None
                ) -> Callable[[], dict[str, Tensor]]:
    """One full update as Trainer.update does it (minus callbacks and logging): losses, backward, clip, Adam.

    `losses_fn(agent, batch)` defaults to the plain losses (with plain Adam); pass
    `lambda a, b: a.training_step(b)[0]` for btrl's (with the agent's own optimizers).
    """
    specs = plain_optimizers(agent) if losses_fn is None else agent.configure_optimizers()
    losses_fn = losses_fn or plain_losses

    def update() -> dict[str, Tensor]:
        losses = losses_fn(agent, batch)
        for spec in specs.values():
            spec.optimizer.zero_grad(set_to_none=True)
        torch.stack([loss.float() for loss in losses.values()]).sum().backward()
        norms = [torch.nn.utils.clip_grad_norm_(spec.params, spec.clip) for spec in specs.values()]
        health = torch.stack([*(v.detach().float() for v in losses.values()), *norms])
        if bool(torch.isfinite(health).all()):  # the one host sync, as in the trainer
            for spec in specs.values():
                spec.optimizer.step()
        return losses

    return update
