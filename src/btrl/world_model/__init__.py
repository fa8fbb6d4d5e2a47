"""World model: encoder, RSSM, reward head; the representation objective plugs in (btrl.objectives)."""

from btrl.networks import MLP, ConvDecoder, ConvEncoder
from btrl.world_model.categorical import CategoricalRSSM, CategoricalState
from btrl.world_model.dreamer_v3 import DreamerV3WorldModel
from btrl.world_model.rssm import RSSM, GaussianState, LatentState, RSSMBase, RSSMState
from btrl.world_model.world_model import WorldModel

__all__ = ["MLP", "RSSM", "CategoricalRSSM", "CategoricalState", "ConvDecoder", "ConvEncoder", "DreamerV3WorldModel",
           "GaussianState", "LatentState", "RSSMBase", "RSSMState", "WorldModel"]
