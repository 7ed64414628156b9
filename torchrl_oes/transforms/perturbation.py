"""Trajectory perturbation ``τ̂ = τ + ε`` on the env side (Online-ES, step 1 of the update)."""
from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import expand_as_right, NestedKey, unravel_key
from torchrl.data.tensor_specs import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _get_reset
from torchrl.envs.utils import ExplorationType, exploration_type

__all__ = ["LinearSigma", "StepwiseSigma", "TrajectoryPerturbation"]


def _next(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    return ("next",) + (key if isinstance(key, tuple) else (key,))


class LinearSigma:
    """Linear σ annealing: ``σ(k) = start · (1 - f) + end · f`` with ``f = min(k / num_updates, 1)``.

    The paper's multi-task setting anneals ``σ`` from ``0.3`` to ``0.03`` over the first 2,500
    updates and keeps it at ``0.03`` afterwards: ``LinearSigma(0.3, 0.03, 2500)``.

    Args:
        start (float): ``σ`` at update ``0``. Must be ``> 0``.
        end (float): ``σ`` from update ``num_updates`` on. Must be ``> 0``.
        num_updates (int): length of the ramp, in optimizer updates. Must be ``>= 1``.

    Examples:
        >>> from torchrl_oes.transforms import LinearSigma
        >>> schedule = LinearSigma(0.3, 0.03, 2500)
        >>> schedule(0), round(schedule(1250), 3), schedule(2500), schedule(10_000)
        (0.3, 0.165, 0.03, 0.03)
    """

    def __init__(self, start: float, end: float, num_updates: int) -> None:
        if not (0 < start < math.inf and 0 < end < math.inf):
            raise ValueError(
                f"LinearSigma: start and end must be finite and > 0, got start={start}, end={end}."
            )
        if isinstance(num_updates, bool) or int(num_updates) != num_updates or num_updates < 1:
            raise ValueError(f"LinearSigma: num_updates must be an int >= 1, got {num_updates!r}.")
        self.start = float(start)
        self.end = float(end)
        self.num_updates = int(num_updates)

    def __call__(self, update_idx: int) -> float:
        frac = min(max(int(update_idx), 0) / self.num_updates, 1.0)
        return self.start * (1.0 - frac) + self.end * frac

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(start={self.start}, end={self.end}, "
            f"num_updates={self.num_updates})"
        )


class StepwiseSigma:
    """Piecewise-constant σ: ``σ(k) = values[min(k, len(values) - 1)]``, the last value held.

    For a few large updates (e.g. |Ω| = 2,500 on a scene pool), where each update should run at
    its own σ: ``StepwiseSigma([0.02, 0.01, 0.005])`` runs update 1 at 0.02, update 2 at 0.01
    and every later one at 0.005.

    Args:
        values (sequence of float): ``σ`` of updates ``0, 1, ...``; each ``> 0``, at least one.

    Examples:
        >>> from torchrl_oes.transforms import StepwiseSigma
        >>> schedule = StepwiseSigma([0.02, 0.01, 0.005])
        >>> schedule(0), schedule(1), schedule(2), schedule(100)
        (0.02, 0.01, 0.005, 0.005)
    """

    def __init__(self, values) -> None:
        try:
            values = [float(v) for v in values]
        except (TypeError, ValueError):
            raise ValueError(f"StepwiseSigma: values must be a sequence of numbers, got {values!r}.") from None
        if not values or not all(v > 0 and math.isfinite(v) for v in values):
            raise ValueError(f"StepwiseSigma: values must be a non-empty list of finite sigmas > 0, got {values!r}.")
        self.values = values

    def __call__(self, update_idx: int) -> float:
        return self.values[min(max(int(update_idx), 0), len(self.values) - 1)]

    def __repr__(self) -> str:
        return f"{type(self).__name__}(values={self.values})"


class _SharedControl:
    """What a :class:`TrajectoryPerturbation` and its clones share besides their buffers: on / off,
    the seed and the noise generator (plain attributes, which ``Transform.clone`` would copy)."""

    __slots__ = ("enabled", "seed", "generator")

    def __init__(self, enabled: bool, seed: int | None, generator: torch.Generator | None) -> None:
        self.enabled, self.seed, self.generator = enabled, seed, generator


class TrajectoryPerturbation(Transform):
    r"""Executes a Gaussian-perturbed action chunk ``τ̂ = τ + ε``, ``ε ~ N(0, σ² I)``, and records it.

    Online-ES (the README's "Online-ES" section) perturbs every chunk ``τ`` the policy generates and lets the
    robot execute ``τ̂``. This transform sits on the env side (outermost, i.e. last in the
    ``Compose``), in the policy's **normalized** action space::

        TransformedEnv(base, Compose(ActionScaling(loc=..., scale=...), TrajectoryPerturbation(sigma=0.03)))

    Its inverse (policy -> env) path reads ``τ`` from ``action_key``, draws ``ε``, forms
    ``τ + ε``, optionally refits it along the chunk dim (``smoothing``) and clips it to
    ``[low, high]``; that *executed* chunk is what goes down to the env. The root ``action_key``
    of the collected data stays ``τ`` (the policy's output). Through the ``"next"`` sub-tensordict
    of the inverse -- which :class:`~torchrl.envs.TransformedEnv` merges into the step output --
    the transform records, per step:

    * ``("next", noise_key)``: ``ε`` (zeros when disabled);
    * ``("next", perturbed_key)``: ``τ + ε`` before refit / clipping;
    * ``("next", executed_key)``: what actually ran (``clip(refit(τ + ε))``).

    (The same entries are also written by the transform's ``_step``, so that they survive when a
    transform further in the chain -- ``MultiAction`` / ``torchrl_oes.envs.ChunkedAction`` in the
    same ``Compose``, which is what nesting ``TransformedEnv`` s auto-unwraps to -- executes the
    chunk from its own inverse and replaces ``"next"``.)

    If an episode ends mid-chunk (``ChunkedAction`` stops executing), the records still hold the
    whole chunk; the unexecuted tail's ``ε`` is independent of ``J`` and only adds variance.

    The three keys are declared as observations (``Unbounded``, the chunk's shape), so
    ``check_env_specs`` passes and the root copies are zero right after a reset (like
    :class:`~torchrl.envs.transforms.LastAction`). Which one the loss regresses onto is a choice,
    and both are kept for it: :class:`~torchrl_oes.objectives.OnlineESLoss` reads
    ``("next", executed_key)`` by default (the feedback ``J`` was earned by the executed motion,
    clipping / refit included), while the recipe's default ``oes.target=perturbed`` points it at
    ``("next", perturbed_key)``, so that ``τ̂ - τ = ε`` exactly (the ES estimator): the executed chunk
    adds a pull back inside the bounds that does not depend on the outcome (``docs/design.md``).

    Args:
        sigma (float, optional): constant noise std in normalized action units. Exactly one of
            ``sigma`` / ``sigma_schedule`` must be given. Must be ``> 0`` (to run without noise,
            use ``enabled=False`` / :meth:`set_enabled` / :meth:`disabled`).

    Keyword Args:
        sigma_schedule (callable, optional): ``update_idx -> σ``, e.g. :class:`LinearSigma`.
            ``σ = sigma_schedule(0)`` at construction; :meth:`step_schedule` (called by the training
            loop after each optimizer update) advances ``update_idx`` and refreshes ``σ``.
        low (float or torch.Tensor, optional): lower bound of the executed chunk (normalized
            units, broadcast against ``[H, A]``). Defaults to ``-1.0``.
        high (float or torch.Tensor, optional): upper bound. Defaults to ``1.0``.
        smoothing (str, optional): ``None`` (default), ``"poly"`` -- least-squares refit of the
            perturbed chunk along ``H`` by a polynomial of degree ``degree`` -- or ``"spline"`` --
            least-squares refit by a natural cubic spline with ``num_knots`` evenly spaced knots.
            The refit is a fixed linear projection computed with :func:`torch.linalg.lstsq` on the
            chunk's device.
        degree (int, optional): polynomial degree for ``smoothing="poly"``, ``< H``.
            Defaults to ``3``.
        num_knots (int, optional): knots of ``smoothing="spline"`` (``2 <= num_knots <= H``).
            Defaults to ``4``.
        noise (str, optional): ``"iid"`` (default): independent ``N(0, σ²)`` entries; ``"smooth"``:
            temporally correlated along ``H`` with a Gaussian kernel of ``noise_length_scale``
            steps, normalized so that every entry still has std ``σ``.
        noise_length_scale (float, optional): correlation length of ``noise="smooth"``, in chunk
            steps. Defaults to ``2.0``.
        mirrored (bool, optional): antithetic sampling: batch rows ``2i`` and ``2i + 1`` (of the
            flattened env batch) get ``ε`` and ``-ε``. Requires an even batch. The transform then
            also writes ``pair_key`` (int64 ``[*B, 1]``), equal for rows ``2i`` / ``2i + 1`` iff
            they were reset together -- :class:`~torchrl_oes.data.SuccessRatioSampler` uses it to
            keep mirrored pairs together. Defaults to ``False``.
        enabled (bool, optional): if ``False`` the chunk runs unperturbed (``ε = 0`` is recorded,
            no refit, only clipping). Defaults to ``True``. The chunk also runs unperturbed under a
            non-random TorchRL exploration type (``set_exploration_type(DETERMINISTIC)``, see
            :attr:`perturbing`); ``.eval()`` does not switch the noise off (TorchRL transforms do
            not follow the train / eval mode).
        generator (torch.Generator, optional): RNG for ``ε`` (on the chunk's device).
        seed (int, optional): seeds a private generator (see :meth:`set_seed`). On a
            ``SerialEnv`` / ``ParallelEnv`` the transform goes on the outer env (one stream for
            the batch, a schedule the loop can step); inside the workers it is refused.
        action_key (NestedKey, optional): the chunk ``τ``. Defaults to ``"action"``.
        noise_key (NestedKey, optional): defaults to ``"action_noise"``.
        perturbed_key (NestedKey, optional): defaults to ``"action_perturbed"``.
        executed_key (NestedKey, optional): defaults to ``"action_executed"``.
        pair_key (NestedKey, optional): mirrored-pair id. Defaults to ``"mirror_pair_id"``.
        reset_key (NestedKey, optional): partial-reset key; defaults to the parent's only one.

    Examples:
        >>> import torch
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> from torchrl.envs.transforms import ActionScaling
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_oes.testing import ToyChunkEnv, ToyChunkPolicy
        >>> from torchrl_oes.transforms import LinearSigma, TrajectoryPerturbation
        >>> perturbation = TrajectoryPerturbation(
        ...     sigma_schedule=LinearSigma(0.3, 0.03, 2500), seed=0
        ... )
        >>> env = TransformedEnv(
        ...     ToyChunkEnv(batch_size=[4]),
        ...     Compose(ActionScaling(loc=0.0, scale=1.0), perturbation),
        ... )
        >>> check_env_specs(env)
        >>> rollout = env.rollout(3, ToyChunkPolicy(2, 4, 2), break_when_any_done=False)
        >>> tau, eps = rollout["action"], rollout["next", "action_noise"]
        >>> torch.allclose(rollout["next", "action_executed"], (tau + eps).clamp(-1, 1))
        True
        >>> perturbation.step_schedule()  # after each optimizer update
        0.29989200830459595
        >>> with perturbation.disabled():  # evaluation: no noise
        ...     rollout = env.rollout(3, ToyChunkPolicy(2, 4, 2), break_when_any_done=False)
        >>> bool((rollout["next", "action_noise"] == 0).all())
        True
    """

    _SMOOTHING = (None, "poly", "spline")
    _NOISE = ("iid", "smooth")

    def __init__(
        self,
        sigma: float | None = None,
        *,
        sigma_schedule: Callable[[int], float] | None = None,
        low: float | torch.Tensor = -1.0,
        high: float | torch.Tensor = 1.0,
        smoothing: Literal["poly", "spline"] | None = None,
        degree: int = 3,
        num_knots: int = 4,
        noise: Literal["iid", "smooth"] = "iid",
        noise_length_scale: float = 2.0,
        mirrored: bool = False,
        enabled: bool = True,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        action_key: NestedKey = "action",
        noise_key: NestedKey = "action_noise",
        perturbed_key: NestedKey = "action_perturbed",
        executed_key: NestedKey = "action_executed",
        pair_key: NestedKey = "mirror_pair_id",
        reset_key: NestedKey | None = None,
    ) -> None:
        action_key = unravel_key(action_key)
        super().__init__(
            in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key]
        )
        if (sigma is None) == (sigma_schedule is None):
            raise ValueError(
                "TrajectoryPerturbation: pass exactly one of sigma (constant, e.g. sigma=0.03 as "
                "in the paper's single-task runs) or sigma_schedule (e.g. "
                "LinearSigma(0.3, 0.03, 2500))."
            )
        if sigma_schedule is not None and not callable(sigma_schedule):
            raise TypeError(
                f"sigma_schedule must be callable (update_idx -> sigma), got {sigma_schedule!r}."
            )
        if smoothing not in self._SMOOTHING:
            raise ValueError(f"smoothing must be one of {self._SMOOTHING}, got {smoothing!r}.")
        if noise not in self._NOISE:
            raise ValueError(f"noise must be one of {self._NOISE}, got {noise!r}.")
        if isinstance(degree, bool) or int(degree) != degree or degree < 0:
            raise ValueError(f"degree must be an int >= 0, got {degree!r}.")
        if isinstance(num_knots, bool) or int(num_knots) != num_knots or num_knots < 2:
            raise ValueError(f"num_knots must be an int >= 2, got {num_knots!r}.")
        if not noise_length_scale > 0:
            raise ValueError(f"noise_length_scale must be > 0, got {noise_length_scale!r}.")
        if generator is not None and seed is not None:
            raise ValueError("Pass either generator or seed, not both.")
        self.sigma_schedule = sigma_schedule
        self.smoothing = smoothing
        self.degree = int(degree)
        self.num_knots = int(num_knots)
        self.noise = noise
        self.noise_length_scale = float(noise_length_scale)
        self.mirrored = bool(mirrored)
        self._control = _SharedControl(bool(enabled), seed, generator)
        self.action_key = action_key
        self.noise_key = unravel_key(noise_key)
        self.perturbed_key = unravel_key(perturbed_key)
        self.executed_key = unravel_key(executed_key)
        self.pair_key = unravel_key(pair_key)
        self._reset_key = None if reset_key is None else unravel_key(reset_key)

        low = torch.as_tensor(low, dtype=torch.get_default_dtype())
        high = torch.as_tensor(high, dtype=torch.get_default_dtype())
        if not (low < high).all():
            raise ValueError(f"low must be < high everywhere, got low={low}, high={high}.")
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.register_buffer("update_idx", torch.zeros((), dtype=torch.long))
        self.register_buffer("sigma", torch.zeros(()))
        self.register_buffer("_pair_counter", torch.zeros((), dtype=torch.long))
        first = sigma if sigma is not None else sigma_schedule(0)
        self._set_sigma(first)

        self._projections: dict = {}
        self._kernels: dict = {}
        self._records = None

    # ------------------------------------------------------------------ sigma
    @staticmethod
    def _check_sigma(value) -> float:
        value = float(value)
        if not (value > 0) or math.isinf(value):
            raise ValueError(
                f"TrajectoryPerturbation: sigma must be a finite float > 0, got {value}. To run "
                "without noise (evaluation), use enabled=False, set_enabled(False) or "
                "`with transform.disabled(): ...`."
            )
        return value

    def _set_sigma(self, value) -> None:
        self._buffers["sigma"].fill_(self._check_sigma(value))

    def __setattr__(self, name, value):
        if name == "sigma" and "_buffers" in self.__dict__ and "sigma" in self._buffers:
            if isinstance(value, torch.Tensor):
                value = value.item()
            self._set_sigma(value)
            return
        super().__setattr__(name, value)

    def step_schedule(self) -> float:
        """Advances the σ schedule by one optimizer update and returns the new ``σ``.

        Call it once after every optimizer step. With a constant ``sigma`` only ``update_idx``
        moves. ``update_idx`` and ``sigma`` are buffers, so a checkpoint resumes the schedule.
        """
        nxt = int(self.update_idx) + 1
        if self.sigma_schedule is not None:
            # checked before anything moves: a schedule that gives an invalid sigma leaves the
            # state as it was (a checkpoint taken after the error resumes where it stood)
            self._set_sigma(self.sigma_schedule(nxt))
        self.update_idx += 1
        return float(self.sigma)

    # ------------------------------------------------------------------ enable / seed
    # on / off, the seed and the generator live in one object that clones share, as they share the
    # buffers (sigma, update_idx, the pair counter): TorchRL clones the transforms of a nested
    # TransformedEnv (and in insert_transform), and the handle the training loop keeps must go on
    # steering the copy the env runs
    @property
    def _enabled(self) -> bool:
        return self._control.enabled

    @_enabled.setter
    def _enabled(self, value: bool) -> None:
        self._control.enabled = bool(value)

    @property
    def _seed(self) -> int | None:
        return self._control.seed

    @_seed.setter
    def _seed(self, value: int | None) -> None:
        self._control.seed = value

    @property
    def generator(self) -> torch.Generator | None:
        """The noise generator (``None``: torch's global RNG, or not created yet after a seed)."""
        return self._control.generator

    @generator.setter
    def generator(self, value: torch.Generator | None) -> None:
        self._control.generator = value

    @property
    def enabled(self) -> bool:
        """Whether chunks are perturbed (``False``: ``ε = 0``, for evaluation)."""
        return self._enabled

    @property
    def perturbing(self) -> bool:
        """Whether the next chunk is perturbed: :attr:`enabled`, and TorchRL's exploration type is
        ``RANDOM`` or unset (the collectors' default). Under ``DETERMINISTIC`` / ``MODE`` / ``MEDIAN`` /
        ``MEAN`` (``torchrl.envs.utils.set_exploration_type``) the chunk runs as is, as TorchRL's
        exploration modules (``AdditiveGaussianModule``) leave the action alone there, and the
        noise generator is not drawn from."""
        if not self._enabled:
            return False
        kind = exploration_type()
        return kind is None or kind == ExplorationType.RANDOM

    def set_enabled(self, enabled: bool = True) -> TrajectoryPerturbation:
        """Turns the perturbation on or off (off: the chunk runs as is, ``ε = 0`` recorded)."""
        self._enabled = bool(enabled)
        return self

    @contextlib.contextmanager
    def disabled(self) -> Iterator[TrajectoryPerturbation]:
        """Context manager that disables the perturbation (evaluation rollouts)."""
        previous = self._enabled
        self._enabled = False
        try:
            yield self
        finally:
            self._enabled = previous

    def set_seed(self, seed: int) -> None:
        """Seeds the noise generator (created on the chunk's device at the next step).

        Call it on the transform itself: TorchRL's ``TransformedEnv.set_seed`` seeds the base env
        only, so ``env.set_seed(s)`` leaves ε's stream as it was."""
        self._seed = int(seed)
        self.generator = None

    # ------------------------------------------------------------------ state
    # The buffers (sigma, the schedule's position, the pair counter, the bounds) are the module's
    # state_dict; on / off, the seed and where the noise stream is are its extra state, so that a
    # TransformedEnv's state_dict (a TorchRL checkpoint) resumes the same epsilon stream.
    def get_extra_state(self) -> dict:
        gen = self.generator
        return {
            "enabled": self._enabled,
            "seed": self._seed,
            "generator_state": None if gen is None else gen.get_state(),
            "generator_device": None if gen is None else str(gen.device),
        }

    def set_extra_state(self, state: dict) -> None:
        self._enabled = bool(state["enabled"])
        self._seed = None if state["seed"] is None else int(state["seed"])
        gen_state, device = state.get("generator_state"), state.get("generator_device")
        if gen_state is None:
            self.generator = None  # torch's global RNG, or created from the seed at the next step
            return
        try:
            gen = torch.Generator(device=device)
            gen.set_state(gen_state)
        except RuntimeError as err:
            raise RuntimeError(
                f"{type(self).__name__}: the saved noise generator lives on {device}, which this "
                f"machine cannot restore ({err}); call set_seed() after loading to start a new stream."
            ) from None
        self.generator = gen

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs) -> None:
        key = prefix + "_extra_state"
        saved = key in state_dict
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)
        if not saved and key in missing_keys:
            missing_keys.remove(key)  # a state saved before 2026-12-24: the buffers only

    def _get_generator(self, device: torch.device) -> torch.Generator | None:
        if self.generator is None and self._seed is not None:
            self.generator = torch.Generator(device=device)
            self.generator.manual_seed(self._seed)
        if (
            self.generator is not None
            and torch.device(self.generator.device).type != torch.device(device).type
        ):
            raise RuntimeError(
                f"TrajectoryPerturbation: generator is on {self.generator.device} but the "
                f"action chunk is on {device}; pass a generator on the env device or use "
                "set_seed()."
            )
        return self.generator

    # ------------------------------------------------------------------ noise / refit
    def _kernel(self, H: int, device, dtype) -> torch.Tensor:
        key = (H, device, dtype)
        K = self._kernels.get(key)
        if K is None:
            t = torch.arange(H, dtype=torch.float64, device=device)
            K = torch.exp(-((t[:, None] - t[None, :]) ** 2) / (2 * self.noise_length_scale**2))
            K = K / K.norm(dim=-1, keepdim=True)  # unit row norm: each entry keeps std sigma
            K = K.to(dtype)
            self._kernels[key] = K
        return K

    def draw_noise(
        self, shape: torch.Size, batch_dims: int, device, dtype, paired: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Draws ``ε`` of ``shape`` = ``[*B, H, A]`` (``batch_dims = len(B)``), std ``σ``.

        Honors ``noise`` (iid / smooth along ``H``) and ``mirrored`` (rows ``2i`` / ``2i + 1`` of
        the flattened batch get ``ε`` / ``-ε``). ``paired`` (``[n // 2]`` bools, mirrored only):
        which row pairs still run one pair's episodes; a pair split by a partial reset (its rows
        hold different pair ids) gets an independent draw for its row ``2i + 1``.
        """
        batch_shape, event_shape = shape[:batch_dims], shape[batch_dims:]
        n = batch_shape.numel()
        if self.mirrored and n % 2:
            raise ValueError(
                "TrajectoryPerturbation(mirrored=True) pairs batch rows (2i, 2i+1) with ε / -ε "
                f"and needs an even env batch, got batch_size={tuple(batch_shape)} ({n} rows)."
            )

        def unit(rows: int) -> torch.Tensor:
            """``rows`` unit-std draws of ``event_shape`` (iid, or smoothed along ``H``)."""
            z = torch.randn(
                (rows, *event_shape), generator=self._get_generator(device), device=device, dtype=dtype
            )
            return self._kernel(z.shape[-2], device, dtype) @ z if self.noise == "smooth" else z

        z = unit(n // 2 if self.mirrored else n)
        if self.mirrored:
            partner = -z
            if paired is not None and not bool(paired.all()):
                split = (~paired.to(device=device, dtype=torch.bool)).nonzero().squeeze(-1)
                partner = partner.index_copy(0, split, unit(split.numel()))
            z = torch.stack([z, partner], 1).reshape(n, *event_shape)
        return (z * self.sigma.to(device=device, dtype=dtype)).reshape(shape)

    def projection(self, H: int, device=None, dtype=torch.float32) -> torch.Tensor | None:
        """The ``[H, H]`` least-squares refit matrix of ``smoothing`` (``None`` without smoothing).

        ``refit(x) = P @ x`` along the chunk dim, ``P = B (BᵀB)⁻¹ Bᵀ`` for the polynomial or
        natural-cubic-spline basis ``B`` (obtained with :func:`torch.linalg.lstsq`).
        """
        if self.smoothing is None:
            return None
        key = (H, torch.device(device) if device is not None else None, dtype)
        P = self._projections.get(key)
        if P is not None:
            return P
        if self.smoothing == "poly":
            if self.degree > H - 1:
                raise ValueError(
                    f"smoothing='poly' with degree={self.degree} needs a chunk of more than "
                    f"{self.degree} steps, got H={H}."
                )
            t = torch.linspace(-1.0, 1.0, H, dtype=torch.float64, device=device)
            basis = torch.stack([t**k for k in range(self.degree + 1)], -1)
        else:
            if self.num_knots > H:
                raise ValueError(
                    f"smoothing='spline' with num_knots={self.num_knots} needs H >= num_knots, "
                    f"got H={H}."
                )
            basis = _natural_cubic_spline_basis(H, self.num_knots, device=device)
        eye = torch.eye(H, dtype=torch.float64, device=device)
        # least squares coefficients of each unit vector: P = basis @ pinv(basis)
        coeffs = torch.linalg.lstsq(basis, eye).solution
        P = (basis @ coeffs).to(dtype)
        self._projections[key] = P
        return P

    def perturb(
        self, action: torch.Tensor, batch_dims: int, paired: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns ``(ε, τ + ε, executed)`` for a chunk ``action`` of shape ``[*B, H, A]``
        (``paired``: see :meth:`draw_noise`)."""
        if action.ndim < batch_dims + 2:
            raise ValueError(
                f"TrajectoryPerturbation expects a chunk {self.action_key!r} of shape "
                f"[*B, H, A] (batch_dims={batch_dims}), got {tuple(action.shape)}."
            )
        if not torch.is_floating_point(action):
            raise TypeError(f"TrajectoryPerturbation needs a float chunk, got {action.dtype}.")
        low = self.low.to(device=action.device, dtype=action.dtype)
        high = self.high.to(device=action.device, dtype=action.dtype)
        if not self.perturbing:
            noise = torch.zeros_like(action)
            return noise, action.clone(), torch.clamp(action, low, high)
        noise = self.draw_noise(action.shape, batch_dims, action.device, action.dtype, paired)
        perturbed = action + noise
        executed = perturbed
        P = self.projection(action.shape[-2], action.device, action.dtype)
        if P is not None:
            executed = P @ executed
        return noise, perturbed, torch.clamp(executed, low, high)

    # ------------------------------------------------------------------ Transform API
    @property
    def reset_key(self) -> NestedKey:
        if self._reset_key is not None:
            return self._reset_key
        parent = self.parent
        if parent is None:
            return "_reset"
        reset_keys = parent.reset_keys
        if len(reset_keys) != 1:
            raise RuntimeError(
                f"{type(self).__name__}: the env has {len(reset_keys)} reset keys; pass reset_key."
            )
        self._reset_key = reset_keys[0]
        return self._reset_key

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.parent is None:
            raise RuntimeError(
                f"{type(self).__name__} is not in an env: it perturbs the chunks an env executes "
                "(TransformedEnv(env, ...)). A ReplayBuffer's extend calls its transforms' inverse, "
                "so here it would add fresh noise to stored chunks and overwrite their records; keep "
                "it in the env's transforms (or call .perturb(chunk, batch_dims) to perturb a batch "
                "by hand)."
            )
        action = tensordict.get(self.action_key, None)
        if action is None:
            raise KeyError(
                f"{type(self).__name__}: the chunk {self.action_key!r} is missing from the input "
                f"tensordict (keys: {list(tensordict.keys(True, True))})."
            )
        pair = paired = None
        if self.mirrored:
            pair = tensordict.get(self.pair_key, None)
            if pair is None:
                pair = self._new_pair_ids(tensordict.batch_size, None, None, action.device)
            rows = pair.reshape(-1, 2)
            paired = rows[:, 0] == rows[:, 1]
        # the chunk is data from here on: nothing downstream backpropagates into the policy
        noise, perturbed, executed = self.perturb(action.detach(), tensordict.batch_dims, paired)
        records = {
            self.noise_key: noise,
            self.perturbed_key: perturbed,
            self.executed_key: executed,
        }
        if self.mirrored:
            records[self.pair_key] = pair
        tensordict.set(self.action_key, executed)
        for key, value in records.items():
            tensordict.set(_next(key), value)
            # also at the root of the step's input: when an episode ends inside the chunk,
            # MultiAction / ChunkedAction skips the outer step (``_step`` below is not called)
            # and the step's output is filled from this root; without this, the last chunk of
            # every episode would carry the previous chunk's records
            tensordict.set(key, value)
        self._records = (tensordict.batch_size, records)
        return tensordict

    def _step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> TensorDictBase:
        # The inverse's "next" entries are merged into the step output by TransformedEnv, unless
        # a transform further in (MultiAction / ChunkedAction in the same Compose) executes the
        # chunk itself from its inverse and replaces "next": write the records again here.
        records, self._records = self._records, None
        if records is not None and records[0] == next_tensordict.batch_size:
            for key, value in records[1].items():
                next_tensordict.set(key, value)
        return next_tensordict

    def _new_pair_ids(self, batch_size, reset, existing, device) -> torch.Tensor:
        n = batch_size.numel()
        if n % 2:
            raise ValueError(
                "TrajectoryPerturbation(mirrored=True) needs an even env batch, got "
                f"batch_size={tuple(batch_size)}."
            )
        start = int(self._pair_counter)
        ids = torch.arange(start, start + n, dtype=torch.long, device=device).view(n // 2, 2)
        if reset is None:
            reset = torch.ones(n, dtype=torch.bool, device=device)
        reset = reset.reshape(n // 2, 2)
        both = reset.all(-1)
        ids[both, 1] = ids[both, 0]  # rows reset together share the pair id
        ids = ids.reshape(*batch_size, 1)
        self._pair_counter += n
        if existing is None:
            return ids
        return torch.where(reset.reshape(*batch_size, 1), ids, existing.reshape(ids.shape))

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        _reset = _get_reset(self.reset_key, tensordict)
        for key, spec in self._chunk_specs().items():
            shape = (*tensordict_reset.batch_size, *spec.shape[self.parent.batch_dims :])
            fill = torch.zeros(shape, dtype=spec.dtype, device=tensordict_reset.device)
            existing = tensordict.get(key, None)
            if existing is not None:
                fill = torch.where(expand_as_right(_reset, existing), fill, existing)
            tensordict_reset.set(key, fill)
        if self.mirrored:
            existing = tensordict.get(self.pair_key, None)
            tensordict_reset.set(
                self.pair_key,
                self._new_pair_ids(
                    tensordict_reset.batch_size,
                    _reset.reshape(tensordict_reset.batch_size),
                    existing,
                    tensordict_reset.device,
                ),
            )
        return tensordict_reset

    def clone(self) -> TrajectoryPerturbation:
        """TorchRL's shallow copy: the clone shares this one's state (σ and its schedule index, the
        pair counter, on / off, the seed and the noise stream), so ``step_schedule()`` /
        ``disabled()`` on either steer both, and the clones' pair ids never collide.

        TorchRL clones transforms when it flattens a nested ``TransformedEnv`` and in
        ``insert_transform``, so the env may run a clone of the transform the training loop holds;
        sharing keeps that handle in control. For an independent copy use ``copy.deepcopy``.
        """
        out = super().clone()
        out._records = None
        out._reset_key = None
        return out

    def _check_batched_worker_compat(self) -> None:
        # called by SerialEnv / ParallelEnv on the transforms of their worker envs. Refused in
        # every form: seeded (or with a generator), the workers' copies draw the same noise; an
        # unseeded one draws from each worker's global RNG, identical across forked workers and not
        # reproducible under spawn; mirrored pair ids collide across workers; and the training
        # loop cannot reach a worker's copy to step its sigma schedule or switch it off.
        raise RuntimeError(
            f"{type(self).__name__} cannot live inside a SerialEnv/ParallelEnv worker: the workers' "
            "copies would draw the same noise (seeded, or forked), colliding mirrored pair ids, and "
            "step_schedule() / set_enabled() could not reach them. Put it on the outer env: "
            f"TransformedEnv(ParallelEnv(N, make_env), {type(self).__name__}(...))."
        )

    def _reset_on_native_autoreset(self, tensordict, tensordict_reset):
        return self._reset(tensordict, tensordict_reset)

    def _chunk_specs(self) -> dict:
        parent = self.parent
        if parent is None:
            raise RuntimeError(
                f"{type(self).__name__} must be attached to an env (TransformedEnv) to build specs."
            )
        try:
            leaf = parent.full_action_spec[self.action_key]
        except KeyError:
            raise KeyError(
                f"{type(self).__name__}: action {self.action_key!r} is not in the parent action "
                f"spec {list(parent.full_action_spec.keys(True, True))}."
            ) from None
        if any(d < 0 for d in leaf.shape):
            raise ValueError(
                f"{type(self).__name__} needs a fixed chunk shape, got action spec shape "
                f"{tuple(leaf.shape)} (a dynamic dim, e.g. from MultiAction). Use "
                "torchrl_oes.envs.ChunkedAction(H) or an env with a fixed chunk_size."
            )
        if len(leaf.shape) < parent.batch_dims + 2:
            raise ValueError(
                f"{type(self).__name__} expects a chunked action [*B, H, A]; the action spec "
                f"{self.action_key!r} has shape {tuple(leaf.shape)} with batch "
                f"{tuple(parent.batch_size)}. Chunk the env first (ChunkedAction / chunk_size)."
            )
        spec = Unbounded(shape=leaf.shape, dtype=leaf.dtype, device=leaf.device)
        return {
            self.noise_key: spec,
            self.perturbed_key: spec.clone(),
            self.executed_key: spec.clone(),
        }

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        parent = self.parent
        if not isinstance(observation_spec, Composite):
            observation_spec = Composite(observation=observation_spec, shape=parent.batch_size)
        for key, spec in self._chunk_specs().items():
            observation_spec[key] = spec
        if self.mirrored:
            observation_spec[self.pair_key] = Unbounded(
                shape=(*parent.batch_size, 1), dtype=torch.long, device=observation_spec.device
            )
        return observation_spec

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # Nothing to do on the forward (env -> policy / replay-buffer sample) path.
        return tensordict

    def __repr__(self) -> str:
        sched = f", sigma_schedule={self.sigma_schedule!r}" if self.sigma_schedule else ""
        return (
            f"{type(self).__name__}(sigma={float(self.sigma):.4g}{sched}, "
            f"update_idx={int(self.update_idx)}, smoothing={self.smoothing}, noise={self.noise}, "
            f"mirrored={self.mirrored}, enabled={self._enabled})"
        )


def _natural_cubic_spline_basis(H: int, num_knots: int, device=None) -> torch.Tensor:
    """``[H, K]`` basis: column ``j`` is the natural cubic spline through ``e_j`` at the knots.

    Knots are evenly spaced over the chunk steps ``0 .. H-1`` (first and last step included);
    natural boundary conditions (zero second derivative at the end knots).
    """
    K = num_knots
    dtype = torch.float64
    knots = torch.linspace(0.0, H - 1.0, K, dtype=dtype, device=device)
    h = knots[1:] - knots[:-1]  # [K-1]
    values = torch.eye(K, dtype=dtype, device=device)  # column j: knot values e_j
    # second derivatives M (K x K, one column per basis function); M_0 = M_{K-1} = 0
    M = torch.zeros(K, K, dtype=dtype, device=device)
    if K > 2:
        A = torch.zeros(K - 2, K - 2, dtype=dtype, device=device)
        rhs = torch.zeros(K - 2, K, dtype=dtype, device=device)
        for i in range(1, K - 1):
            r = i - 1
            A[r, r] = 2 * (h[i - 1] + h[i])
            if r > 0:
                A[r, r - 1] = h[i - 1]
            if r < K - 3:
                A[r, r + 1] = h[i]
            rhs[r] = 6 * (
                (values[i + 1] - values[i]) / h[i] - (values[i] - values[i - 1]) / h[i - 1]
            )
        M[1:-1] = torch.linalg.solve(A, rhs)
    t = torch.arange(H, dtype=dtype, device=device)
    seg = torch.clamp(torch.searchsorted(knots, t, right=True) - 1, 0, K - 2)
    x0, x1, hs = knots[seg], knots[seg + 1], h[seg]
    a = (x1 - t)[:, None]
    b = (t - x0)[:, None]
    hs = hs[:, None]
    y0, y1, m0, m1 = values[seg], values[seg + 1], M[seg], M[seg + 1]
    return (
        m0 * a**3 / (6 * hs)
        + m1 * b**3 / (6 * hs)
        + (y0 / hs - m0 * hs / 6) * a
        + (y1 / hs - m1 * hs / 6) * b
    )
