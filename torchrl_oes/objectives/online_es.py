"""The Online-ES loss: feedback-weighted regression of the policy onto its perturbed chunks."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, expand_as_right, unravel_key
from torchrl.objectives.common import LossModule

from torchrl_oes.objectives._keys import map_observation_keys

__all__ = ["OnlineESLoss"]

_FEEDBACK_VALUES = {"failure_aware": (-1.0, 1.0), "success_only": (0.0, 1.0)}


class OnlineESLoss(LossModule):
    r"""Online-ES loss for flow-matching (or any regenerable) chunk policies.

    Implements the Online-ES update (the README's "Online-ES" section): for the trajectories ``i`` of a buffer
    ``Ω`` with feedback ``J_i`` and chunks ``k`` generated from ``(o_ik, z_ik)`` and executed as
    ``τ̂_ik``,

    .. math::

        L = \frac{1}{|Ω|} \sum_{i \in Ω} \sum_k J_i \, \lVert τ̂_{ik} - π_θ(o_{ik}, z_{ik}) \rVert^2,

    with ``τ̂`` detached and ``π_θ(o, z)`` recomputed **with gradients** by
    ``actor.regenerate(td)`` from the stored latent ``z``. At the parameters that collected the
    data, ``τ̂ - π_θ(o, z) = ε`` and ``∇L = -2/|Ω| Σ J ε ∇_θ τ``: the ES direction projected into
    parameter space through the policy's Jacobian.

    **Which τ̂.** ``executed_action`` defaults to ``("next", "action_executed")``, written by
    :class:`~torchrl_oes.transforms.TrajectoryPerturbation`: the chunk that actually ran (after the
    optional refit and the clipping to the action bounds). ``J`` is the feedback of that motion,
    so its difference to ``τ`` is the perturbation that was evaluated. Clipping biases it at the
    bounds: for ``τ`` at a bound, ``E[clip(τ + ε) − τ] = ∓σ/√(2π) ≈ ∓0.4σ``, first order in ``σ``
    while the ES signal ``E[J ε]`` is second order, so a J-weighted batch pulls saturated entries
    (a gripper dimension the demos hold at ±1) inward. ``set_keys(executed_action=("next",
    "action_perturbed"))`` regresses onto the unclipped ``τ + ε`` instead (the recipe's default,
    ``oes.target=perturbed``).

    **Normalization.** Per chunk, ``‖·‖²`` is summed over the ``H × A`` entries
    (``chunk_reduction="sum"``, the squared norm of the paper; ``"mean"`` averages them instead).
    With ``reduction="mean"`` and ``average="trajectories"`` (default) the chunk terms are summed
    and divided by ``|Ω|``, the number of distinct trajectories (``traj_ids``) having at least one
    unmasked chunk -- the paper's estimator, in which a trajectory weighs in proportion to its
    number of chunks. ``average="chunks"`` divides by the number of unmasked chunks instead
    (same direction, a batch-dependent scale). Without a ``traj_ids`` entry every chunk counts
    as its own trajectory (both choices agree). ``reduction="sum"`` returns the plain sum and
    ``reduction="none"`` the per-chunk terms ``J ‖·‖²`` (masked ones zeroed). Reductions go through
    :meth:`~torchrl.objectives.LossModule._reduce_loss`, so padding masks (TorchRL's
    :attr:`loss_mask_key`: ``"auto"`` by default, which reads ``("collector", "mask")`` and the value
    estimators' ``"shifted_valid"`` when present; ``set_keys(mask=key)`` names one entry) and weights
    behave as in TorchRL.
    With per-trajectory ``weight`` ``w_i``, ``"mean"`` divides by ``Σ_i w_i`` instead of ``|Ω|``.

    Args:
        actor_network (TensorDictModuleBase): the policy. Anything with ``in_keys`` and a
            ``regenerate(tensordict) -> Tensor`` method that recomputes the chunk
            ``[*B, H, A]`` from the observation entries and the latent ``z`` (its ``noise_key``
            attribute, ``"flow_noise"`` by default) with gradients. Only parameters with
            ``requires_grad=True`` (the action expert) receive gradients.

    Keyword Args:
        feedback (str, optional): ``"failure_aware"`` (default; ``J ∈ {+1, -1}``) or
            ``"success_only"`` (``J ∈ {1, 0}``). A feedback value outside the mode's set raises.
        baseline (str, optional): ``None`` / ``"none"`` (default: ``J`` as given, the paper's
            estimator) or ``"mean"``: each term is weighted by ``J_i - b`` with ``b`` the mean
            feedback of the trajectories in the batch (``Σ_i w_i J_i / Σ_i w_i`` with weights),
            detached -- the ES baseline. At fresh data with ``τ̂ = τ + ε`` (the recipe's
            ``oes.target=perturbed``), ``E[ε] = 0`` and ``ε`` is drawn after ``(o, z)``, so
            ``b Σ ε ∇_θ τ`` has mean zero (a clipped ``τ̂`` adds a correction that does not
            average out, and the baseline then removes ``b`` times it): the direction is the same in
            expectation, with less variance when the batch is mostly one outcome (at a success
            rate ``p``, ``Σ_i (J_i - b)²`` is ``|Ω| · 4p(1-p)`` instead of ``|Ω|``). With it the
            two feedback modes give the same direction (``failure_aware``'s centered ``J`` is
            twice ``success_only``'s), and an all-success batch gives a zero loss.
        average (str, optional): ``"trajectories"`` (default) or ``"chunks"``: what ``"mean"``
            divides by (see above).
        chunk_reduction (str, optional): ``"sum"`` (default) or ``"mean"`` over a chunk's entries.
        reduction (str, optional): ``"mean"`` (default), ``"sum"`` or ``"none"``.

    Input keys (configurable with :meth:`set_keys`, nested keys allowed):
        * ``observation``: the observation entries; ``None`` (default) uses the actor's
          ``in_keys``. A key or list of keys is mapped, in order, onto the actor's ``in_keys``.
        * ``noise``: the latent ``z``. Defaults to the actor's ``noise_key`` (``"flow_noise"``).
        * ``executed_action``: ``τ̂``. Defaults to ``("next", "action_executed")``.
        * ``feedback``: ``J`` per chunk (``[*B]`` or ``[*B, 1]``, constant within a trajectory).
          Defaults to ``"feedback"``.
        * ``action`` (optional, metrics only): ``τ`` as collected. Defaults to the actor's
          ``action_key`` (``"action"``).
        * ``traj_ids`` (optional): trajectory ids. Defaults to ``("collector", "traj_ids")``.
        * ``weight`` (optional): per-trajectory weights. Defaults to ``"trajectory_weight"``.
        * ``mask`` (optional): padding mask. ``set_keys(mask=key)`` makes ``key`` the
          :attr:`loss_mask_key`; until then TorchRL's ``"auto"`` reads ``("collector", "mask")``
          and ``"shifted_valid"`` (each when present; chunks masked by either are left out).

    :attr:`in_keys` lists the required entries only (so that ``td.select(*loss.in_keys)`` works
    on any batch); the optional ones are read when present. Keep them when you subset a batch:
    without ``traj_ids`` the ``"mean"`` divides by the number of chunks instead of ``|Ω|``.

    Returns (from :meth:`forward`): a ``TensorDict(batch_size=[])`` with ``"loss_oes"`` and the
    detached metrics ``"num_success"`` / ``"num_failure"`` (trajectories with ``J > 0`` /
    ``J <= 0``, counted per trajectory when ``traj_ids`` are present, else per chunk),
    ``"feedback_mean"`` (mean ``J``, same counting), ``"num_trajectories"``, ``"num_chunks"``,
    ``"drift"`` (mean ``‖π_θ(o, z) - τ‖`` at the current parameters: ``~0`` on fresh data) and
    ``"noise_norm"`` (mean ``‖τ̂ - τ‖``) -- the last two NaN when ``action`` is absent or shaped
    otherwise than ``τ̂``, so that every :attr:`out_keys` entry is always there -- and
    ``"feedback_baseline"`` (the ``b`` subtracted from ``J``; ``0`` without a baseline).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_oes.objectives.online_es import OnlineESLoss
        >>> from torchrl_oes.testing import ToyChunkPolicy
        >>> policy = ToyChunkPolicy(obs_dim=2, chunk_size=4, action_dim=2)
        >>> td = policy(TensorDict({"observation": torch.randn(6, 2)}, batch_size=[6]))
        >>> td["next", "action_executed"] = td["action"] + 0.1 * torch.randn(6, 4, 2)
        >>> td["feedback"] = torch.tensor([1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
        >>> td["collector", "traj_ids"] = torch.tensor([0, 0, 1, 1, 2, 2])
        >>> loss_fn = OnlineESLoss(policy)
        >>> out = loss_fn(td)
        >>> out["loss_oes"].backward()
        >>> int(out["num_success"]), int(out["num_failure"]), float(out["drift"])
        (2, 1, 0.0)
        >>> policy.encoder.weight.grad is None  # frozen encoder: no gradient
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (see the class docstring).

        Attributes:
            observation (NestedKey or list of NestedKey, optional): observation entries;
                ``None``: the actor's ``in_keys``.
            noise (NestedKey): latent ``z``. Defaults to ``"flow_noise"``.
            executed_action (NestedKey): ``τ̂``. Defaults to ``("next", "action_executed")``.
            feedback (NestedKey): ``J``. Defaults to ``"feedback"``.
            action (NestedKey): ``τ`` (metrics only, optional). Defaults to ``"action"``.
            traj_ids (NestedKey): trajectory ids (optional). Defaults to
                ``("collector", "traj_ids")``.
            weight (NestedKey): per-trajectory weights (optional). Defaults to
                ``"trajectory_weight"``.
            mask (NestedKey): padding mask (optional). Defaults to ``("collector", "mask")``.
        """

        observation: NestedKey | list | None = None
        noise: NestedKey = "flow_noise"
        executed_action: NestedKey = ("next", "action_executed")
        feedback: NestedKey = "feedback"
        action: NestedKey = "action"
        traj_ids: NestedKey = ("collector", "traj_ids")
        weight: NestedKey = "trajectory_weight"
        mask: NestedKey = ("collector", "mask")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    actor_network: TensorDictModuleBase
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModuleBase,
        *,
        feedback: Literal["failure_aware", "success_only"] = "failure_aware",
        baseline: Literal["none", "mean"] | None = None,
        average: Literal["trajectories", "chunks"] = "trajectories",
        chunk_reduction: Literal["sum", "mean"] = "sum",
        reduction: Literal["mean", "sum", "none"] = "mean",
    ) -> None:
        if not callable(getattr(actor_network, "regenerate", None)):
            raise TypeError(
                "OnlineESLoss needs a policy with a `regenerate(tensordict) -> Tensor` method "
                f"(the regenerate contract of docs/design.md); got {type(actor_network).__name__}."
            )
        if feedback not in _FEEDBACK_VALUES:
            raise ValueError(
                f"feedback must be one of {tuple(_FEEDBACK_VALUES)}, got {feedback!r}."
            )
        if baseline not in (None, "none", "mean"):
            raise ValueError(f"baseline must be None, 'none' or 'mean', got {baseline!r}.")
        if average not in ("trajectories", "chunks"):
            raise ValueError(f"average must be 'trajectories' or 'chunks', got {average!r}.")
        if chunk_reduction not in ("sum", "mean"):
            raise ValueError(f"chunk_reduction must be 'sum' or 'mean', got {chunk_reduction!r}.")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}.")
        self._in_keys = None
        self._out_keys = None
        super().__init__()
        self.convert_to_functional(actor_network, "actor_network")
        # follow the actor's own keys for z / τ unless the user renames them
        self._restore_actor_keys(("noise", "action"))
        self.feedback = feedback
        self.baseline = None if baseline == "none" else baseline
        self.average = average
        self.chunk_reduction = chunk_reduction
        self.reduction = reduction

    # ------------------------------------------------------------------ keys
    def _restore_actor_keys(self, names) -> None:
        """Sets ``noise`` / ``action`` to the actor's own ``noise_key`` / ``action_key`` (when it
        has them): their defaults for this loss."""
        for name in names:
            key = getattr(self.actor_network, {"noise": "noise_key", "action": "action_key"}[name], None)
            if key is not None:
                setattr(self.tensor_keys, name, unravel_key(key))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # No value estimator. ``set_keys(noise=None)`` / ``(action=None)`` go back to the actor's
        # keys (TorchRL's set_keys resets to the class defaults). A new ``mask`` key becomes the
        # loss mask entry.
        self._restore_actor_keys([k for k in ("noise", "action") if k in kwargs and kwargs[k] is None])
        if "mask" in kwargs:
            mask = kwargs["mask"]
            self.loss_mask_key = "auto" if mask is None else mask
        self._in_keys = None

    @property
    def _actor_noise_key(self) -> NestedKey:
        return unravel_key(getattr(self.actor_network, "noise_key", "flow_noise"))

    def _observation_keys(self) -> list[tuple[NestedKey, NestedKey]]:
        """``(key in the data, key the actor reads)`` pairs."""
        noise_key = self._actor_noise_key
        actor_keys = [
            unravel_key(k) for k in self.actor_network.in_keys if unravel_key(k) != noise_key
        ]
        return list(zip(map_observation_keys(self.tensor_keys.observation, actor_keys, "OnlineESLoss"), actor_keys))

    @property
    def in_keys(self):
        if self._in_keys is None:
            keys = self.tensor_keys
            self._in_keys = [
                *(k for k, _ in self._observation_keys()),
                keys.noise,
                keys.executed_action,
                keys.feedback,
            ]
        return self._in_keys

    @in_keys.setter
    def in_keys(self, value):
        self._in_keys = value

    @property
    def out_keys(self):
        if self._out_keys is None:
            self._out_keys = [
                "loss_oes",
                "num_success",
                "num_failure",
                "num_trajectories",
                "num_chunks",
                "feedback_mean",
                "drift",
                "noise_norm",
                "feedback_baseline",
            ]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, value):
        self._out_keys = value

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _get(tensordict: TensorDictBase, key: NestedKey, role: str) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"OnlineESLoss: missing {role} entry {key!r} in the input tensordict. Available "
                f"keys: {sorted(map(str, tensordict.keys(True, True)))}. Rename it with "
                "loss.set_keys(...)."
            )
        return value

    @staticmethod
    def _per_chunk(value: torch.Tensor, batch_shape: torch.Size, key: NestedKey) -> torch.Tensor:
        """``[*B]`` or ``[*B, 1]`` -> ``[*B]``."""
        if value.shape == batch_shape:
            return value
        if value.shape == (*batch_shape, 1):
            return value.squeeze(-1)
        raise ValueError(
            f"OnlineESLoss: {key!r} must have shape {tuple(batch_shape)} or "
            f"{(*batch_shape, 1)} (one value per chunk), got {tuple(value.shape)}."
        )

    def _valid_mask(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        mask = None
        batch_shape = tensordict.batch_size
        for key in self._loss_mask_keys():
            entry = tensordict.get(key, None)
            if entry is None:
                continue
            entry = entry.bool()
            while entry.ndim > len(batch_shape) and entry.shape[-1] == 1:
                entry = entry.squeeze(-1)
            try:
                entry = entry.expand(batch_shape)
            except RuntimeError:
                raise ValueError(
                    f"OnlineESLoss: the mask {key!r} has shape {tuple(tensordict.get(key).shape)}; it "
                    f"needs one value per chunk, shape {tuple(batch_shape)} or {(*batch_shape, 1)} "
                    "(the loss masks whole chunks, not chunk steps)."
                ) from None
            mask = entry if mask is None else mask & entry
        return mask

    def _renamed_error(self, err: Exception, obs_keys) -> Exception:
        """The actor's error about an input, with the data keys the loss read it from: the loss
        hands the actor its inputs under the actor's own key names, so the actor's message names
        those, not the (renamed) keys of the user's batch."""
        renamed = [(a, d) for d, a in [*obs_keys, (self.tensor_keys.noise, self._actor_noise_key)] if a != d]
        if not renamed:
            return err
        message = err.args[0] if err.args else str(err)
        where = ", ".join(f"{a!r} from {d!r}" for a, d in renamed)
        return type(err)(f"{message} (OnlineESLoss hands the actor {where} of the input tensordict.)")

    def _check_feedback(self, feedback: torch.Tensor, valid: torch.Tensor) -> None:
        values = feedback[valid]
        if not torch.isfinite(values).all():
            raise ValueError(
                f"OnlineESLoss: the feedback {self.tensor_keys.feedback!r} contains NaN/inf "
                f"({int((~torch.isfinite(values)).sum())} entries)."
            )
        allowed = _FEEDBACK_VALUES[self.feedback]
        ok = torch.zeros_like(values, dtype=torch.bool)
        for a in allowed:
            ok |= values == a
        if not ok.all():
            bad = sorted({float(v) for v in values[~ok].unique()[:8]})
            other = "success_only" if self.feedback == "failure_aware" else "failure_aware"
            if all(v in _FEEDBACK_VALUES[other] for v in bad):
                hint = f"Use feedback={other!r} or fix the sampler's feedback setting."
            else:  # neither mode takes these values: the data is wrong, not the mode
                hint = (
                    f"No feedback mode takes these values ({'failure_aware'!r}: "
                    f"{set(_FEEDBACK_VALUES['failure_aware'])}, {'success_only'!r}: "
                    f"{set(_FEEDBACK_VALUES['success_only'])}): check what writes that entry."
                )
            raise ValueError(
                f"OnlineESLoss(feedback={self.feedback!r}) expects J in {set(allowed)}, got "
                f"{bad} in {self.tensor_keys.feedback!r}. {hint}"
            )

    # ------------------------------------------------------------------ forward
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Computes ``loss_oes`` and the metrics (see the class docstring).

        Args:
            tensordict (TensorDictBase): chunks of the trajectories of ``Ω``, with batch shape
                ``[*B]`` (typically ``[num_chunks]``): observations, ``z``, ``τ̂``, ``J`` (and
                optionally ``τ``, trajectory ids, weights, a padding mask).

        Returns:
            ``TensorDict(batch_size=[])`` with ``"loss_oes"`` and detached metrics.
        """
        keys = self.tensor_keys
        batch_shape = tensordict.batch_size
        if len(batch_shape) == 0:
            raise ValueError(
                "OnlineESLoss expects a batch of chunks (batch_size [*B] with at least one dim), "
                "got a tensordict with batch_size []."
            )
        obs_keys = self._observation_keys()
        regen_td = TensorDict({}, batch_size=batch_shape, device=tensordict.device)
        for data_key, actor_key in obs_keys:
            regen_td.set(actor_key, self._get(tensordict, data_key, "observation"))
        regen_td.set(self._actor_noise_key, self._get(tensordict, keys.noise, "noise z"))
        executed = self._get(tensordict, keys.executed_action, "executed chunk τ̂").detach()
        feedback = self._get(tensordict, keys.feedback, "feedback J")
        feedback = self._per_chunk(feedback, batch_shape, keys.feedback).to(executed.dtype)

        valid = self._valid_mask(tensordict)
        if valid is None:
            valid_or_all = torch.ones(batch_shape, dtype=torch.bool, device=executed.device)
        else:
            valid_or_all = valid
        if not torch.isfinite(executed[valid_or_all]).all():
            raise ValueError(
                f"OnlineESLoss: the executed chunk {keys.executed_action!r} contains NaN/inf "
                f"({int((~torch.isfinite(executed[valid_or_all])).sum())} entries)."
            )
        self._check_feedback(feedback, valid_or_all)
        if valid is not None:
            # masked (padding) chunks may hold anything, NaN included: zero what they feed into
            # differentiable ops (the regenerated chunk, J), since a NaN there would reach the
            # gradients through 0 * NaN in the backward even though the loss masks it out
            feedback = torch.where(valid, feedback, 0)
            regen_td = regen_td.apply(
                lambda x: torch.where(expand_as_right(valid.to(x.device), x), x, torch.zeros_like(x))
            )

        with self.actor_network_params.to_module(self.actor_network):
            try:
                chunk = self.actor_network.regenerate(regen_td)
            except (KeyError, ValueError) as err:
                raise self._renamed_error(err, obs_keys) from err
        if chunk.shape != executed.shape:
            raise ValueError(
                f"OnlineESLoss: shape mismatch between the executed chunk {keys.executed_action!r} "
                f"{tuple(executed.shape)} and the regenerated chunk {tuple(chunk.shape)} "
                "(both should be [*B, H, A])."
            )
        if executed.ndim <= len(batch_shape):
            raise ValueError(
                f"OnlineESLoss: the chunk {keys.executed_action!r} has shape "
                f"{tuple(executed.shape)}, no event dims beyond the batch {tuple(batch_shape)}."
            )
        event_dims = tuple(range(len(batch_shape), executed.ndim))
        if valid is not None:
            # the same for the executed chunk: a masked row regresses onto its own regeneration
            executed = torch.where(
                valid.reshape(*batch_shape, *(1,) * len(event_dims)), executed, chunk.detach()
            )
        weight = tensordict.get(keys.weight, None)
        if weight is not None:
            weight = self._per_chunk(weight, batch_shape, keys.weight).to(executed.dtype)
            w_valid = weight[valid_or_all]
            if not (torch.isfinite(w_valid).all() and (w_valid >= 0).all()):
                raise ValueError(f"OnlineESLoss: weights {keys.weight!r} must be finite and >= 0.")
            weight = torch.where(valid_or_all, weight, 0)

        traj_ids = tensordict.get(keys.traj_ids, None)
        trajectories = None  # (number of trajectories, each valid chunk's trajectory index), found once
        if traj_ids is not None:
            traj_ids = self._per_chunk(traj_ids, batch_shape, keys.traj_ids)
            uniq, inverse = torch.unique(traj_ids[valid_or_all], return_inverse=True)
            trajectories = (uniq.numel(), inverse)
            per_trajectory = self.baseline == "mean" or (self.reduction == "mean" and self.average == "trajectories")
            if weight is not None and per_trajectory:  # one weight per trajectory, as J: checked the same way
                if self._per_trajectory_value(weight[valid_or_all], trajectories) is None:
                    raise ValueError(
                        f"OnlineESLoss: the weights {keys.weight!r} differ between chunks of the same "
                        f"trajectory ({keys.traj_ids!r}); they are one value per trajectory."
                    )

        if self.baseline == "mean":
            b = self._trajectory_mean(feedback, valid_or_all, weight, trajectories)
        else:
            b = feedback.new_zeros(())
        sq = (executed - chunk).pow(2)
        sq = sq.sum(event_dims) if self.chunk_reduction == "sum" else sq.mean(event_dims)
        per_chunk = (feedback - b) * sq

        if self.reduction == "none":
            loss = self._reduce_loss(per_chunk, tensordict, reduction="none", weights=weight)
        elif self.reduction == "sum":
            loss = self._reduce_loss(per_chunk, tensordict, reduction="sum", weights=weight)
        elif self.average == "chunks" or trajectories is None:
            loss = self._reduce_loss(per_chunk, tensordict, reduction="mean", weights=weight)
        else:
            total = self._reduce_loss(per_chunk, tensordict, reduction="sum", weights=weight)
            loss = total / self._num_omega(valid_or_all, weight, trajectories).clamp_min(
                torch.finfo(total.dtype).tiny
            )

        metrics = self._metrics(
            tensordict, executed, chunk.detach(), feedback, trajectories, valid_or_all
        )
        metrics["feedback_baseline"] = b.detach()
        return TensorDict({"loss_oes": loss, **metrics}, batch_size=[])

    @staticmethod
    def _per_trajectory_value(values: torch.Tensor, trajectories: tuple[int, torch.Tensor]) -> torch.Tensor | None:
        """Each trajectory's value (``values``: one per valid chunk), or ``None`` when the chunks of
        one trajectory disagree (J and the weights are one value per trajectory)."""
        num, inverse = trajectories
        first = torch.full((num,), values.numel(), dtype=torch.long, device=values.device)
        first = first.scatter_reduce(0, inverse, torch.arange(values.numel(), device=values.device), reduce="amin")
        per_trajectory = values[first]
        return per_trajectory if torch.equal(per_trajectory[inverse], values) else None

    @staticmethod
    def _per_trajectory_mean(values: torch.Tensor, trajectories: tuple[int, torch.Tensor]) -> torch.Tensor:
        """The mean of ``values`` (one per valid chunk) over each trajectory's chunks."""
        num, inverse = trajectories
        counts = torch.zeros(num, dtype=values.dtype, device=values.device).index_add_(
            0, inverse, torch.ones_like(values)
        )
        return torch.zeros_like(counts).index_add_(0, inverse, values) / counts

    @classmethod
    def _trajectory_mean(
        cls, feedback: torch.Tensor, valid: torch.Tensor, weight: torch.Tensor | None,
        trajectories: tuple[int, torch.Tensor] | None,
    ) -> torch.Tensor:
        """``b = Σ_i w_i J_i / Σ_i w_i`` over the trajectories of ``Ω`` (one ``J_i`` each)."""
        J = feedback[valid]
        w = None if weight is None else weight[valid]
        if trajectories is not None:
            J = cls._per_trajectory_mean(J, trajectories)
            if w is not None:  # one weight per trajectory: the mean of its chunks' weights
                w = cls._per_trajectory_mean(w, trajectories)
        if J.numel() == 0:
            return J.new_zeros(())
        if w is None:
            return J.mean()
        return (w * J).sum() / w.sum().clamp_min(torch.finfo(J.dtype).tiny)

    @classmethod
    def _num_omega(
        cls, valid: torch.Tensor, weight: torch.Tensor | None, trajectories: tuple[int, torch.Tensor]
    ) -> torch.Tensor:
        """``|Ω|`` (or ``Σ_i w_i``): trajectories with at least one valid chunk."""
        if weight is None:
            return torch.as_tensor(float(trajectories[0]), device=valid.device)
        # one weight per trajectory: the mean of its (valid) chunks' weights
        return cls._per_trajectory_mean(weight[valid], trajectories).sum()

    def _metrics(self, tensordict, executed, chunk, feedback, trajectories, valid) -> dict:
        keys = self.tensor_keys
        num_chunks = valid.sum()
        with torch.no_grad():
            J = feedback[valid]
            if trajectories is not None:
                J_traj = self._per_trajectory_value(J, trajectories)
                if J_traj is None:
                    raise ValueError(
                        f"OnlineESLoss: the feedback {keys.feedback!r} differs between chunks of "
                        f"the same trajectory ({keys.traj_ids!r}); J is one value per trajectory."
                    )
            else:
                J_traj = J
            denom = max(int(num_chunks), 1)
            out = {
                "num_success": (J_traj > 0).sum(),
                "num_failure": (J_traj <= 0).sum(),
                "num_trajectories": torch.as_tensor(J_traj.numel(), device=J_traj.device),
                "num_chunks": num_chunks,
                "feedback_mean": J_traj.mean() if J_traj.numel() else J_traj.new_zeros(()),
            }
            nan = executed.new_full((), float("nan"))
            out["drift"] = out["noise_norm"] = nan  # not measured: no tau of the chunk's shape
            action = tensordict.get(keys.action, None)
            if action is not None and action.shape == executed.shape:
                action = action.detach().to(executed.dtype)
                event_dims = tuple(range(valid.ndim, executed.ndim))
                drift = (chunk - action).pow(2).sum(event_dims).sqrt()
                noise = (executed - action).pow(2).sum(event_dims).sqrt()
                out["drift"] = torch.where(valid, drift, 0).sum() / denom
                out["noise_norm"] = torch.where(valid, noise, 0).sum() / denom
        return {k: v.detach() for k, v in out.items()}
