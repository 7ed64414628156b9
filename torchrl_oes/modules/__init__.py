"""Policy modules: the flow-matching action-chunk actor, its velocity networks, its SDE sampler."""
from __future__ import annotations

from torchrl_oes.modules.flow_matching import (
    DiTVelocityNet,
    fit_normalization,
    FlowMatchingActor,
    make_flow_actor,
    MLPVelocityNet,
    sinusoidal_time_embedding,
)
from torchrl_oes.modules.flow_sde import FlowChainDistribution, FlowSDEActor

__all__ = [
    "DiTVelocityNet",
    "FlowChainDistribution",
    "FlowMatchingActor",
    "FlowSDEActor",
    "MLPVelocityNet",
    "fit_normalization",
    "make_flow_actor",
    "sinusoidal_time_embedding",
]
