"""Env-side transforms: the Online-ES trajectory perturbation."""
from __future__ import annotations

from torchrl_oes.transforms.perturbation import LinearSigma, StepwiseSigma, TrajectoryPerturbation

__all__ = ["LinearSigma", "StepwiseSigma", "TrajectoryPerturbation"]
