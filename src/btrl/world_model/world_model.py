"""The world model: encoder, RSSM, reward head and a swappable representation objective."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from btrl.errors import ConfigError
from btrl.objectives.base import Objective
from btrl.objectives.diagnostics import collapse_metrics
from btrl.networks import MLP, ConvEncoder, keras_init_
from btrl.world_model.rssm import FREE_NATS_MODES, RSSM, LatentState, kl_weights

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _channels_first(obs_shape: tuple[int, int, int]) -> tuple[int, int, int]:
    """(3, H, W) from an image shape given as (3, H, W) or (H, W, 3)."""
    if len(obs_shape) != 3 or min(obs_shape) <= 0:
        raise ConfigError(f"obs_shape must be three positive sizes, got {obs_shape}")
    if obs_shape[0] == 3:
        return tuple(obs_shape)
    if obs_shape[-1] == 3:
        return (3, obs_shape[0], obs_shape[1])
    raise ConfigError(f"obs_shape must be (3, H, W) or (H, W, 3), got {obs_shape}")


class WorldModel(nn.Module):
    """Dreamer v1 world model; the representation objective (decoder, critic or projectors) is a plug-in."""

    def __init__(self, obs_shape: tuple[int, int, int], action_dim: int, objective: Callable[..., Objective],
                 cnn_depth: int = 32, deter: int = 200, stoch: int = 30, hidden: int = 200,
                 reward_units: int = 400, reward_layers: int = 2, min_std: float = 0.1,
                 free_nats: float = 3.0, kl_scale: float = 1.0, reward_scale: float = 1.0,
                 kl_balance: float | str | None = None, free_nats_mode: str = "batch") -> None:
        super().__init__()
        height = self._check_settings(obs_shape, free_nats, kl_scale, reward_scale, kl_balance, free_nats_mode)
        self.encoder = ConvEncoder(cnn_depth, in_channels=3, size=height)
        self.rssm = RSSM(action_dim, self.encoder.out_dim, deter=deter, stoch=stoch, hidden=hidden,
                         min_std=min_std)
        self.reward_head = MLP(self.rssm.feat_dim, 1, reward_units, reward_layers)
        self._attach_objective(objective, action_dim, "v1")
        self.apply(keras_init_)

    def _check_settings(self, obs_shape: tuple[int, int, int], free_nats: float, kl_scale: float,
                        reward_scale: float, kl_balance: float | str | None, free_nats_mode: str) -> int:
        """ConfigError for a bad setting before anything is built; keeps the loss settings; -> image size."""
        self.obs_shape = _channels_first(tuple(obs_shape))  # (3, H, W)
        _, height, width = self.obs_shape
        if height != width:
            raise ConfigError(f"images must be square, got {height}x{width}")
        for name, value in {"free_nats": free_nats, "kl_scale": kl_scale, "reward_scale": reward_scale}.items():
            if value < 0:
                raise ConfigError(f"WorldModel {name} must be >= 0, got {value}")
        kl_weights(kl_balance)
        if free_nats_mode not in FREE_NATS_MODES:
            raise ConfigError(f"model.free_nats_mode must be one of {', '.join(FREE_NATS_MODES)}, "
                              f"got {free_nats_mode!r}")
        self.kl_balance, self.free_nats_mode, self.free_nats = kl_balance, free_nats_mode, free_nats
        self._loss_scales = {"reward": reward_scale, "kl": kl_scale}
        return height

    def _attach_objective(self, objective: Callable[..., Objective], action_dim: int, networks: str) -> None:
        """Build the objective on this model's sizes (its networks in the model's style) and the loss weights."""
        self.objective = objective(embed_dim=self.encoder.out_dim, feat_dim=self.rssm.feat_dim,
                                   obs_shape=self.obs_shape, networks=networks)
        if not isinstance(self.objective, Objective):
            raise ConfigError(f"objective must build an Objective, got {type(self.objective).__name__}")
        self.action_dim = action_dim
        self.embed_dim = self.encoder.out_dim
        self.feat_dim = self.rssm.feat_dim
        self.scales = {"objective": self.objective.weight, **self._loss_scales}

    def preprocess(self, obs: Tensor) -> Tensor:
        """uint8 (..., H, W, 3) -> float (..., 3, H, W) in [-0.5, 0.5]; (..., 3, H, W) input is accepted too."""
        c, h, w = self.obs_shape
        if obs.shape[-3:] == (h, w, c):
            # The permuted view of an HWC array is already channels_last, the layout the encoder wants.
            obs = obs.movedim(-1, -3)
        assert obs.shape[-3:] == self.obs_shape, obs.shape
        assert obs.dtype == torch.uint8, obs.dtype  # (the in-place scaling below must not touch a float input)
        # One new tensor, scaled in place: this runs on B·T full images per update.
        return obs.to(torch.float32).mul_(1 / 255).sub_(0.5)

    def encode(self, obs: Tensor) -> Tensor:
        """Embedding (..., E) of uint8 observations (..., H, W, 3)."""
        return self.encoder(self.preprocess(obs))

    def reward(self, feat: Tensor) -> Tensor:
        """Predicted reward mean (...,) for features (..., F)."""
        return self.reward_head(feat).squeeze(-1)

    def reward_loss(self, feat: Tensor, reward: Tensor) -> tuple[Tensor, Tensor]:
        """(-log N(reward; prediction, 1) averaged over (B, T), the prediction (B, T)) for feat (B, T, F)."""
        pred = self.reward(feat)  # (B, T)
        return 0.5 * (reward - pred).pow(2).mean() + _HALF_LOG_2PI, pred

    def loss(self, batch: dict[str, Tensor],
             diagnostics: bool = False) -> tuple[Tensor, dict[str, Tensor], LatentState]:
        """World-model loss on a replay batch -> (loss, metrics, posterior states (B, T, ...))."""
        obs = self.preprocess(batch["obs"])  # (B, T, 3, H, W)
        B, T = obs.shape[:2]
        assert batch["reward"].shape == (B, T), batch["reward"].shape
        embed = self.encoder(obs)  # (B, T, E)
        post, prior = self.rssm.observe(embed, batch["action"], batch["is_first"])
        feat = post.feat  # (B, T, F)
        with self.objective.recording(diagnostics):
            objective_loss, objective_metrics = self.objective.loss(obs, embed, post, prior)
        reward_loss, reward_pred = self.reward_loss(feat, batch["reward"])  # (), (B, T)
        kl_loss, kl = self.rssm.kl_loss(post, prior, self.free_nats, self.kl_balance, self.free_nats_mode)

        terms = {"objective": objective_loss, "reward": reward_loss, "kl": kl_loss}
        assert terms.keys() == self.scales.keys(), (terms.keys(), self.scales.keys())
        model_loss = sum(self.scales[k] * v for k, v in terms.items())

        metrics = {f"loss/{k}": v.detach() for k, v in terms.items()}
        metrics["loss/model"] = model_loss.detach()
        with torch.no_grad():
            metrics["world_model/kl"] = kl.detach()
            metrics["world_model/prior_entropy"] = prior.entropy().mean()
            metrics["world_model/post_entropy"] = post.entropy().mean()
            metrics["world_model/reward_mae"] = (batch["reward"] - reward_pred).abs().mean()
        metrics.update(objective_metrics)
        if diagnostics:
            with torch.no_grad():
                metrics.update(collapse_metrics(embed.flatten(0, 1), "diagnostics/embed"))
                metrics.update(collapse_metrics(feat.flatten(0, 1), "diagnostics/feat"))
                metrics.update(self.objective.images())
        return model_loss, metrics, post

    @torch.no_grad()
    def open_loop_prediction(self, batch: dict[str, Tensor], context: int = 5, horizon: int | None = None,
                             num_videos: int = 6) -> Tensor | None:
        """Video (N, T, 3, H, 3W) in [0, 1] of truth | prediction | error; None without a decoder.

        The first `context` frames are filtered (reconstructions), the rest imagined open-loop with the
        batch's own actions.
        """
        if not self.objective.has_decoder:
            return None
        obs = self.preprocess(batch["obs"][:num_videos])  # (N, T, 3, H, W)
        action, is_first = batch["action"][:num_videos], batch["is_first"][:num_videos]
        T = obs.shape[1]
        horizon = T - context if horizon is None else min(horizon, T - context)
        if context < 1 or horizon < 0:
            raise ConfigError(f"open-loop prediction needs 1 <= context <= T={T}, got {context}")
        post, _ = self.rssm.observe(self.encoder(obs[:, :context]), action[:, :context], is_first[:, :context])
        state, feats = post[:, -1], [post.feat]
        for t in range(context, context + horizon):
            state = self.rssm.img_step(state, action[:, t])
            feats.append(state.feat.unsqueeze(1))
        model = self.objective.decode(torch.cat(feats, 1)) + 0.5  # (N, context + horizon, 3, H, W)
        truth = obs[:, :context + horizon] + 0.5
        error = (model - truth + 1) / 2
        return torch.cat([truth, model, error], -1).clamp(0, 1)
