"""torchrl_oes: Online-ES for flow-matching action-chunk policies, as TorchRL components."""

__version__ = "0.1.0"
