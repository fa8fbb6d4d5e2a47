"""Representation objectives: Dreamer (reconstruction), CVRL (InfoNCE), BTRL (Barlow Twins)."""

from btrl.objectives.barlow import BarlowTwinsObjective, barlow_twins_loss
from btrl.objectives.base import Objective
from btrl.objectives.diagnostics import collapse_metrics
from btrl.objectives.infonce import InfoNCEObjective, info_nce_loss
from btrl.objectives.reconstruction import ReconstructionObjective

__all__ = ["BarlowTwinsObjective", "InfoNCEObjective", "Objective", "ReconstructionObjective",
           "barlow_twins_loss", "collapse_metrics", "info_nce_loss"]
