"""Behaviour learning in imagination: actor, critic, λ-returns (Dreamer v1 and DreamerV3)."""

from btrl.behavior.actor_critic import Actor, ActorCritic, Critic, frozen, lambda_return
from btrl.behavior.dreamer_v3 import (
    BoundedNormalActor,
    DreamerV3Behavior,
    PercentileNormalizer,
    TwoHotCritic,
)
from btrl.networks import symexp, symlog, two_hot

__all__ = ["Actor", "ActorCritic", "BoundedNormalActor", "Critic", "DreamerV3Behavior", "PercentileNormalizer",
           "TwoHotCritic", "frozen", "lambda_return", "symexp", "symlog", "two_hot"]
