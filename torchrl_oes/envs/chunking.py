"""Execute action chunks with TorchRL's :class:`~torchrl.envs.transforms.MultiAction`."""
from __future__ import annotations

import weakref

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
            ``"mean"``, ``"last"``, ``"stack"``); see ``MultiAction``. ``stack_rewards=True`` /
            ``False`` alone means ``"stack"`` / the last reward, as in ``MultiAction``; giving both
            so that they disagree is refused.
        **kwargs: other ``MultiAction`` keyword arguments.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_oes.envs import ManiSkillEnv, ChunkedAction
        >>> base = ManiSkillEnv("PushCube-v1", sim_backend="cpu", control_mode="pd_ee_delta_pos")
        >>> env = TransformedEnv(base, ChunkedAction(8))
        >>> env.action_spec.shape
        torch.Size([1, 8, 4])
    """

    def __init__(self, chunk_size: int, *, reward_aggregation: str | None = None, **kwargs) -> None:
        if isinstance(chunk_size, bool) or int(chunk_size) != chunk_size or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}.")
        if kwargs.get("dim", 1) != 1:
            raise ValueError("ChunkedAction stacks actions right after the batch dims (dim=1).")
        stack = kwargs.get("stack_rewards")
        if reward_aggregation is None and stack is None:
            reward_aggregation = "sum"
        elif reward_aggregation is not None and stack is not None and stack != (reward_aggregation == "stack"):
            raise ValueError(
                f"ChunkedAction: stack_rewards={stack!r} and reward_aggregation={reward_aggregation!r} "
                "disagree; give one of them (reward_aggregation='stack' stacks the rewards)."
            )
        super().__init__(reward_aggregation=reward_aggregation, **kwargs)
        self.chunk_size = int(chunk_size)
        self._chunk_event_shapes: dict | None = None  # chunk key -> (H, *one action's event shape)
        # the env they were read from, held weakly (an id() could be reused by a later env)
        self._shapes_owner: weakref.ref | None = None

    def _owner(self):
        try:
            return self.container
        except (AttributeError, ValueError):  # not in an env yet (a Compose that is not in one)
            return None

    def _read_from_owner(self) -> bool:
        """Whether the remembered chunk shapes were read from the env this transform is in now."""
        owner = self._owner()
        if self._shapes_owner is None:  # read outside an env (or a copy's, which reads again)
            return owner is None
        return owner is not None and self._shapes_owner() is owner

    def __getstate__(self):
        state = super().__getstate__()
        state["_shapes_owner"] = None  # a weak reference: the copy reads its own env's shapes
        return state

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # the chunk shapes of the env this transform is in (read once per env: a clone, or a
        # Compose moved to another env, reads its new parent's)
        if self._chunk_event_shapes is None or not self._read_from_owner():
            self._event_shapes_from_parent()
        for key, event in self._chunk_event_shapes.items():
            chunk = tensordict.get(key, None)
            if chunk is not None and tuple(chunk.shape[tensordict.ndim :]) != event:
                raise ValueError(
                    f"ChunkedAction expects {key!r} of shape [*batch, {self.chunk_size}, action_dim] "
                    f"([*batch, {', '.join(map(str, event))}] here; batch "
                    f"{tuple(tensordict.shape)}), got {tuple(chunk.shape)}."
                )
        return super()._inv_call(tensordict)

    def _event_shapes_from_parent(self) -> None:
        try:
            parent = self.parent
        except ValueError:  # TorchRL's error for a Compose that is not in an env
            parent = None
        if parent is None:
            raise RuntimeError(
                "ChunkedAction executes chunks in an env: put it in a TransformedEnv "
                "(TransformedEnv(env, ChunkedAction(H))) before stepping."
            )
        self._remember_shapes(parent.full_action_spec, len(parent.batch_size))

    def _remember_shapes(self, action_spec, ndim: int) -> None:
        """The chunk shapes ``_inv_call`` checks, and the env they were read from."""
        self._chunk_event_shapes = self._event_shapes(action_spec, ndim)
        owner = self._owner()
        self._shapes_owner = None if owner is None else weakref.ref(owner)

    def _keys(self, action_spec) -> list[tuple]:
        action_keys = self.in_keys_inv or list(action_spec.keys(True, True))
        return list(zip(action_keys, self.out_keys_inv or action_keys))

    def _event_shapes(self, action_spec, ndim: int) -> dict:
        return {
            chunk_key: (self.chunk_size, *action_spec[action_key].shape[ndim:])
            for action_key, chunk_key in self._keys(action_spec)
        }

    def transform_input_spec(self, input_spec: TensorSpec) -> TensorSpec:
        ndim = input_spec.ndim
        base = input_spec["full_action_spec"] if "full_action_spec" in input_spec.keys() else None
        fixed = {}
        if base is not None:
            self._remember_shapes(base, ndim)
            for action_key, chunk_key in self._keys(base):
                # MultiAction makes the chunk dim dynamic (-1); the same spec at the fixed length,
                # whatever its kind (Bounded, Categorical, OneHot, ...): one action's spec repeated H times
                leaf = base[action_key]
                shape = (*leaf.shape[:ndim], self.chunk_size, *leaf.shape[ndim:])
                fixed[chunk_key] = leaf.unsqueeze(ndim).expand(shape).clone()
        input_spec = super().transform_input_spec(input_spec)
        action_spec = input_spec["full_action_spec"]
        for chunk_key, leaf in fixed.items():
            action_spec[chunk_key] = leaf
        input_spec["full_action_spec"] = action_spec
        return input_spec
