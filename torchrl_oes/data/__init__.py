"""Replay-buffer pieces: the Online-ES trajectory sampler."""
from __future__ import annotations

from torchrl_oes.data.success_ratio import OmegaFillTimeout, OmegaNotReady, SuccessRatioSampler

__all__ = ["OmegaFillTimeout", "OmegaNotReady", "SuccessRatioSampler"]
