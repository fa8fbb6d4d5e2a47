"""DreamerV3's world model (Hafner et al. 2023) behind the same interface as Dreamer v1's: `model=dreamer_v3`.

What changes against `world_model.py`, each piece as the 2023 paper's code (danijar/dreamerv3 commit 8fa35f8,
`nets.py` RSSM / ImageEncoderResnet's plain-conv form / MLP, `configs.yaml`) has it:

- Latents: `stoch` categorical variables of `classes` classes (32 × 32), 1% uniform mix, straight-through
  samples; a LayerNorm GRU (update bias -1) from a learned initial state (`categorical.py`).
- Encoder, decoder and reward head: LayerNorm + SiLU after every hidden layer (`networks.py`).
- Reward: a 255-bin two-hot head over symlog(reward) with a zero output layer (first predictions exactly 0).
- KL: dyn 0.5 · max(1, KL(sg(post) || prior)) + rep 0.1 · max(1, KL(post || sg(prior))), the free nat per
  time step (`kl_balance: dreamerv3_2023`, `free_nats_mode: step`).
- Decoder (objective=dreamer): the squared error summed over H × W × C, no Gaussian constant.

Not here: the continuation head (DMC has no terminals), the ResNet encoder of later versions, LaProp/AGC.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from btrl.networks import NormConvEncoder, TwoHotHead, keras_init_
from btrl.objectives.base import Objective
from btrl.world_model.categorical import CategoricalRSSM
from btrl.world_model.world_model import WorldModel


class DreamerV3WorldModel(WorldModel):
    """DreamerV3's world model; the representation objective plugs in as in Dreamer v1's (its networks in v3 style)."""

    def __init__(self, obs_shape: tuple[int, int, int], action_dim: int, objective: Callable[..., Objective],
                 cnn_depth: int = 32, deter: int = 512, stoch: int = 32, classes: int = 32, hidden: int = 512,
                 unimix: float = 0.01, learned_init: bool = True, reward_units: int = 512, reward_layers: int = 2,
                 reward_bins: int = 255, free_nats: float = 1.0, kl_scale: float = 1.0, reward_scale: float = 1.0,
                 kl_balance: float | str | None = "dreamerv3_2023", free_nats_mode: str = "step") -> None:
        nn.Module.__init__(self)
        height = self._check_settings(obs_shape, free_nats, kl_scale, reward_scale, kl_balance, free_nats_mode)
        self.encoder = NormConvEncoder(cnn_depth, in_channels=3, size=height)
        self.rssm = CategoricalRSSM(action_dim, self.encoder.out_dim, deter=deter, stoch=stoch, classes=classes,
                                    hidden=hidden, unimix=unimix, learned_init=learned_init)
        self.reward_head = TwoHotHead(self.rssm.feat_dim, reward_units, reward_layers, reward_bins, "symlog")
        self._attach_objective(objective, action_dim, "v3")
        # Glorot-uniform kernels, zero biases: the variance of DreamerV3's fan-average init (no GRUCell here).
        self.apply(keras_init_)
        with torch.no_grad():  # the reward head's zero output layer, after the init above
            self.reward_head.net[-1].weight.zero_()

    def reward(self, feat: Tensor) -> Tensor:
        """Predicted reward (...,): symexp of the expected symlog bin."""
        return self.reward_head(feat)

    def reward_loss(self, feat: Tensor, reward: Tensor) -> tuple[Tensor, Tensor]:
        """(Cross-entropy of the two-hot symlog(reward) averaged over (B, T), the prediction (B, T))."""
        logits = self.reward_head.logits(feat)  # (B, T, K)
        return self.reward_head.cross_entropy(logits, reward).mean(), self.reward_head.predict(logits.detach())
