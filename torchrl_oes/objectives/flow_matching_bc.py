"""Supervised (behaviour cloning) conditional flow-matching loss for :class:`FlowMatchingActor`."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey, expand_as_right
from torchrl.objectives.common import LossModule

from torchrl_oes.modules.flow_matching import FlowMatchingActor
from torchrl_oes.objectives._keys import map_observation_keys

__all__ = ["FlowMatchingBCLoss"]


class FlowMatchingBCLoss(LossModule):
    """Conditional flow-matching (rectified-flow) loss for behaviour cloning of action chunks.

    Implements the conditional flow-matching objective of
    `Flow Matching for Generative Modeling <https://arxiv.org/abs/2210.02747>`_ (Lipman et al.,
    2023) with the straight (rectified-flow) path of
    `Flow Straight and Fast <https://arxiv.org/abs/2209.03003>`_ (Liu et al., 2023), used as
    the offline SFT stage before Online-ES adaptation. For a demo chunk ``A`` and observation
    ``o``:

    1. sample ``t ~ U(0, 1)`` per sample and ``z ~ N(0, I)`` of the chunk's shape;
    2. ``A_t = (1 - t) z + t A``, whose velocity is ``A - z``;
    3. loss = ``‖v_θ(A_t, t, enc(o)) - (A - z)‖²``, averaged over action dims and over the
       chunk steps that are not padding (``action_is_pad`` ``True`` = padded, excluded), then
       reduced over the batch with :meth:`_reduce_loss` (which also honours
       ``("collector", "mask")``).

    Normalization convention: the demo chunks in the data are in **env units**; the loss maps
    them to the actor's normalized action space with ``actor.normalize_action`` (the actor's
    ``action_loc`` / ``action_scale``, see :func:`~torchrl_oes.modules.fit_normalization`) before
    building the flow, so the actor learns the flow its ``forward`` integrates. Pass
    ``normalize_targets=False`` if the data already holds normalized chunks. Observations are
    normalized and encoded by the actor itself.

    Args:
        actor_network (FlowMatchingActor): the policy; only its ``action_expert`` gets gradients
            (the encoder is frozen).

    Keyword Args:
        normalize_targets (bool, optional): normalize the target chunks with the actor's action
            normalization. Defaults to ``True``.
        reduction (str, optional): ``"mean"`` (over valid steps), ``"sum"`` or ``"none"``
            (``[*B, H]`` per-step losses, padded steps set to ``0``). Defaults to ``"mean"``.

    .. note::
        The input tensordict holds:

        * the observation (``self.tensor_keys.observation``, or the actor's ``in_keys`` when it is
          ``None``, the default), ``[*B, *obs_shape]``;
        * ``self.tensor_keys.action``: the demo chunk, ``[*B, H, action_dim]``;
        * optionally ``self.tensor_keys.action_is_pad``: bool ``[*B, H]``, ``True`` on padded steps.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_oes.modules import make_flow_actor
        >>> actor = make_flow_actor(obs_dim=3, action_dim=2, chunk_size=4, hidden=32)
        >>> loss_fn = FlowMatchingBCLoss(actor)
        >>> td = TensorDict(
        ...     observation=torch.randn(8, 3),
        ...     action=torch.randn(8, 4, 2),
        ...     action_is_pad=torch.zeros(8, 4, dtype=torch.bool),
        ...     batch_size=[8],
        ... )
        >>> loss_td = loss_fn(td)
        >>> loss_td["loss_flow"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            observation (NestedKey, list of NestedKey or None): the observation entry, or a list
                mapped in order onto the actor's ``in_keys`` (an actor with several); ``None``
                reads the actor's ``in_keys``. Defaults to ``None``.
            action (NestedKey): the demo action chunk (target), ``[*B, H, action_dim]``.
                Defaults to ``"action"``.
            action_is_pad (NestedKey): bool padding mask ``[*B, H]``, ``True`` where the chunk
                step is padding (past the episode end). Optional in the data. Defaults to
                ``"action_is_pad"``.
        """

        observation: NestedKey | list | None = None
        action: NestedKey = "action"
        action_is_pad: NestedKey = "action_is_pad"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    actor_network: FlowMatchingActor
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams | None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def __init__(
        self,
        actor_network: FlowMatchingActor,
        *,
        normalize_targets: bool = True,
        reduction: Literal["mean", "sum", "none"] = "mean",
    ) -> None:
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}.")
        for attr in ("action_expert", "observation_features", "normalize_action"):
            if not hasattr(actor_network, attr):
                raise TypeError(
                    f"FlowMatchingBCLoss needs a FlowMatchingActor-like actor with "
                    f"`{attr}`, got {type(actor_network).__name__}."
                )
        self._in_keys = None
        self._out_keys = None
        super().__init__()
        self.convert_to_functional(actor_network, "actor_network")
        self.normalize_targets = normalize_targets
        self.reduction = reduction

    def _set_in_keys(self) -> None:
        # the required keys only (as OnlineESLoss): action_is_pad is read when present, so data
        # without a pad mask still passes td.select(*loss.in_keys)
        self._in_keys = [
            *self._observation_keys(),
            self.tensor_keys.action,
        ]

    def _observation_keys(self) -> list[NestedKey]:
        return map_observation_keys(self.tensor_keys.observation, self.actor_network.in_keys, "FlowMatchingBCLoss")

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, value: list[NestedKey]) -> None:
        self._in_keys = value

    @property
    def out_keys(self) -> list[NestedKey]:
        if self._out_keys is None:
            self._out_keys = ["loss_flow"]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, value: list[NestedKey]) -> None:
        self._out_keys = value

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Computes the flow-matching BC loss.

        Args:
            tensordict (TensorDictBase): observations, demo chunks and (optionally) padding mask.

        Returns:
            ``TensorDict(batch_size=[])`` with ``"loss_flow"``.
        """
        actor = self.actor_network
        horizon, action_dim = actor.chunk_size, actor.action_dim
        with self.actor_network_params.to_module(actor, preserve_module_state=False):
            obs_keys = self._observation_keys()
            obs = actor.read_observation(tensordict, obs_keys)
            # rows masked out by ("collector", "mask") (or the loss's mask key) may hold anything,
            # NaN included: they are zeroed before they enter the graph, since 0 * NaN in the
            # backward would reach the gradients even though the reduction drops them
            row_mask = self._masked_rows(tensordict, obs, len(getattr(actor, "obs_shape", (None,))))
            if row_mask is not None:
                obs = torch.where(expand_as_right(row_mask, obs), obs, torch.zeros_like(obs))
            features, batch_shape = actor.observation_features(obs, keys=obs_keys)
            target = tensordict.get(self.tensor_keys.action, default=None)
            if target is None:
                raise KeyError(
                    f"FlowMatchingBCLoss: missing target action chunk "
                    f"{self.tensor_keys.action!r} in the input tensordict."
                )
            expected = (*batch_shape, horizon, action_dim)
            if tuple(target.shape) != expected:
                raise ValueError(
                    f"FlowMatchingBCLoss: action chunk {self.tensor_keys.action!r} has shape "
                    f"{tuple(target.shape)}, expected {expected} ([*batch, chunk_size, "
                    "action_dim], batch from the observation)."
                )
            target = target.to(features.dtype)
            if self.normalize_targets:
                target = actor.normalize_action(target)

            valid = self._valid_steps(tensordict, batch_shape, horizon, target.device)
            if row_mask is not None:
                steps = row_mask.reshape(*batch_shape, 1).expand(*batch_shape, horizon)
                zeroed = steps if valid is None else valid & steps
            else:
                zeroed = valid
            if zeroed is not None:
                # Padded targets (and those of masked rows) may hold anything (NaN included):
                # zero them so that nothing non-finite reaches the graph; their steps are masked
                # out below.
                target = torch.where(zeroed.unsqueeze(-1), target, torch.zeros_like(target))

            noise = torch.randn_like(target)
            t = torch.rand(batch_shape, dtype=target.dtype, device=target.device)
            t_b = t.reshape(*batch_shape, 1, 1)
            a_t = (1 - t_b) * noise + t_b * target
            velocity = actor.action_expert(
                a_t.reshape(-1, horizon, action_dim), t.reshape(-1), features
            ).reshape(expected)
        loss = (velocity - (target - noise)).pow(2).mean(-1)  # [*B, H]

        if valid is None:
            loss = self._reduce_loss(loss, tensordict)
        elif self.reduction == "none":
            loss = self._reduce_loss(
                torch.where(valid, loss, torch.zeros_like(loss)), tensordict
            )
        else:
            loss = self._reduce_loss(loss, tensordict, mask=valid)
        return TensorDict({"loss_flow": loss}, batch_size=[])

    def _masked_rows(
        self, tensordict: TensorDictBase, obs: torch.Tensor, n_event: int
    ) -> torch.Tensor | None:
        """The rows the reduction keeps (``[*B]`` bool) under the loss's mask keys
        (``("collector", "mask")`` by default), or ``None`` when there is no such entry. A mask
        that varies over the chunk steps is left to the reduction."""
        batch_shape = obs.shape[: obs.ndim - n_event]
        mask = None
        for key in self._loss_mask_keys():
            entry = tensordict.get(key, default=None)
            if entry is None:
                continue
            entry = entry.to(device=obs.device, dtype=torch.bool)
            while entry.ndim > len(batch_shape) and entry.shape[-1] == 1:
                entry = entry.squeeze(-1)
            if tuple(entry.shape) != tuple(batch_shape):
                return None  # per-step or other shapes: _reduce_loss checks and applies them
            mask = entry if mask is None else mask & entry
        return mask

    def _valid_steps(
        self,
        tensordict: TensorDictBase,
        batch_shape: torch.Size,
        horizon: int,
        device: torch.device,
    ) -> torch.Tensor | None:
        is_pad = tensordict.get(self.tensor_keys.action_is_pad, default=None)
        if is_pad is None:
            return None
        if is_pad.shape == (*batch_shape, horizon, 1):
            is_pad = is_pad.squeeze(-1)
        if tuple(is_pad.shape) != (*batch_shape, horizon):
            raise ValueError(
                f"FlowMatchingBCLoss: padding mask {self.tensor_keys.action_is_pad!r} has shape "
                f"{tuple(is_pad.shape)}, expected {(*batch_shape, horizon)} ([*batch, chunk_size])."
            )
        return ~is_pad.to(device=device, dtype=torch.bool)
