"""TorchRL loss modules of SPVT: the safety loss (usable by any agent) and the imitation loss."""

from spvt_rl.objectives.imitation import ImitationLoss
from spvt_rl.objectives.safety import SafetyLoss, SafetyTermSettings, frozen_copy

__all__ = ["ImitationLoss", "SafetyLoss", "SafetyTermSettings", "frozen_copy"]
