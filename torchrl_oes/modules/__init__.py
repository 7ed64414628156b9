"""Policy modules: the flow-matching action-chunk actor and its velocity networks."""
from __future__ import annotations

from torchrl_oes.modules.flow_matching import (
    DiTVelocityNet,
    fit_normalization,
    FlowMatchingActor,
    make_flow_actor,
    MLPVelocityNet,
    sinusoidal_time_embedding,
)

__all__ = [
    "DiTVelocityNet",
    "FlowMatchingActor",
    "MLPVelocityNet",
    "fit_normalization",
    "make_flow_actor",
    "sinusoidal_time_embedding",
]
