"""Representation objectives: Dreamer (reconstruction), CVRL (InfoNCE), BTRL (Barlow Twins), TPC, none."""

from btrl.objectives.barlow import BarlowTwinsObjective, barlow_twins_loss
from btrl.objectives.base import NoObjective, Objective
from btrl.objectives.diagnostics import collapse_metrics
from btrl.objectives.infonce import InfoNCEObjective, info_nce_loss
from btrl.objectives.reconstruction import ReconstructionObjective
from btrl.objectives.tpc import TPCObjective

__all__ = ["BarlowTwinsObjective", "InfoNCEObjective", "NoObjective", "Objective", "ReconstructionObjective",
           "TPCObjective",
           "barlow_twins_loss", "collapse_metrics", "info_nce_loss"]
