"""Execute action chunks with TorchRL's :class:`~torchrl.envs.transforms.MultiAction`."""
from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.data.tensor_specs import TensorSpec
from torchrl.envs.transforms import MultiAction

__all__ = ["ChunkedAction"]


class ChunkedAction(MultiAction):
    """:class:`~torchrl.envs.transforms.MultiAction` with a fixed chunk length ``H`` in the spec.

    TorchRL's ``MultiAction`` advertises a dynamic chunk dimension (``-1``), which a policy,
    ``check_env_specs`` or ``rand_action`` cannot size. Chunk policies always emit ``H`` actions,
    so this subclass declares the action as ``[*batch, H, action_dim]`` and rejects a chunk of
    another length with a clear error. Execution is ``MultiAction``'s: the ``H`` actions run one
    base step each; an env whose episode ends mid-chunk skips the rest of the chunk (no action
    runs into the next episode) and reports the ``success`` / ``done`` of the step it ended on.

    Args:
        chunk_size: ``H``, the number of actions per chunk.

    Keyword Args:
        reward_aggregation: how the executed steps' rewards are combined (``"sum"`` default,
            ``"mean"``, ``"last"``, ``"stack"``); see ``MultiAction``.
        **kwargs: other ``MultiAction`` keyword arguments.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_oes.envs import ManiSkillEnv, ChunkedAction
        >>> env = TransformedEnv(ManiSkillEnv("PushCube-v1", sim_backend="cpu"), ChunkedAction(8))
        >>> env.action_spec.shape
        torch.Size([1, 8, 4])
    """

    def __init__(self, chunk_size: int, *, reward_aggregation: str = "sum", **kwargs) -> None:
        if isinstance(chunk_size, bool) or int(chunk_size) != chunk_size or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}.")
        if kwargs.get("dim", 1) != 1:
            raise ValueError("ChunkedAction stacks actions right after the batch dims (dim=1).")
        super().__init__(reward_aggregation=reward_aggregation, **kwargs)
        self.chunk_size = int(chunk_size)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        parent = self.parent
        chunk_keys = self.out_keys_inv or parent.action_keys
        for key in chunk_keys:
            chunk = tensordict.get(key, None)
            if chunk is not None and (
                chunk.ndim <= tensordict.ndim or chunk.shape[tensordict.ndim] != self.chunk_size
            ):
                raise ValueError(
                    f"ChunkedAction expects {key!r} of shape [*batch, {self.chunk_size}, "
                    f"action_dim] (batch {tuple(tensordict.shape)}), got {tuple(chunk.shape)}."
                )
        return super()._inv_call(tensordict)

    def transform_input_spec(self, input_spec: TensorSpec) -> TensorSpec:
        input_spec = super().transform_input_spec(input_spec)
        action_spec = input_spec["full_action_spec"]
        ndim = input_spec.ndim
        for key in self.out_keys_inv or list(action_spec.keys(True, True)):
            # MultiAction made this dim dynamic (-1): rebuild it at the fixed length
            action_spec[key] = _fix_dim(action_spec[key], ndim, self.chunk_size)
        input_spec["full_action_spec"] = action_spec
        return input_spec


def _fix_dim(spec: TensorSpec, dim: int, size: int) -> TensorSpec:
    """A copy of ``spec`` whose (dynamic) dimension ``dim`` has length ``size``."""
    shape = list(spec.shape)
    shape[dim] = size
    space = getattr(spec, "space", None)
    low = getattr(space, "low", None)
    if low is not None:
        from torchrl.data.tensor_specs import Bounded

        lo = space.low.select(dim, 0).unsqueeze(dim).expand(shape).clone()
        hi = space.high.select(dim, 0).unsqueeze(dim).expand(shape).clone()
        return Bounded(low=lo, high=hi, shape=shape, dtype=spec.dtype, device=spec.device)
    return type(spec)(shape=shape, dtype=spec.dtype, device=spec.device)
