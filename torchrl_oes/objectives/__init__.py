"""Losses: supervised flow-matching BC (SFT) and Online-ES adaptation."""
from __future__ import annotations

from torchrl_oes.objectives.flow_matching_bc import FlowMatchingBCLoss
from torchrl_oes.objectives.online_es import OnlineESLoss

__all__ = ["FlowMatchingBCLoss", "OnlineESLoss"]
