"""Behaviour learning in imagination: actor, critic, λ-returns."""

from btrl.behavior.actor_critic import Actor, ActorCritic, Critic, frozen, lambda_return

__all__ = ["Actor", "ActorCritic", "Critic", "frozen", "lambda_return"]
