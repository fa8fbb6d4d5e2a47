"""World model: encoder, RSSM, reward head; the representation objective plugs in (btrl.objectives)."""

from btrl.networks import MLP, ConvDecoder, ConvEncoder
from btrl.world_model.rssm import RSSM, RSSMState
from btrl.world_model.world_model import WorldModel

__all__ = ["MLP", "RSSM", "ConvDecoder", "ConvEncoder", "RSSMState", "WorldModel"]
