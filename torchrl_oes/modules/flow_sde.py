"""A stochastic denoising chain for a flow-matching policy: a log-likelihood for PPO / GRPO.

The deterministic :class:`~torchrl_oes.modules.FlowMatchingActor` integrates
``dA/dt = v_θ(A_t, t, o)`` from ``A_0 = z``; its chunk has no tractable density. Following
π_RL (`π_RL: Online RL Fine-tuning for Flow-based Vision-Language-Action Models
<https://arxiv.org/abs/2510.25889>`_, "Flow-Noise" / "Flow-SDE") and ReinFlow
(`<https://arxiv.org/abs/2505.22094>`_), :class:`FlowSDEActor` makes every integration step a
Gaussian transition around the same step of the same velocity network::

    A_{k+1} = μ_θ(A_k, t_k, o) + σ_k ξ_k,    ξ_k ~ N(0, I),   k = 0 .. K-1
    μ_θ(A_k, t_k, o) = A_k + Δt v_θ(A_k, t_k, o)            (Euler; the midpoint step for
                                                               integrator="midpoint")

so that the whole chain ``A_0 .. A_K`` (stored in the tensordict) has the density::

    log π_θ(A_{1:K} | A_0, o) = Σ_k log N(A_{k+1}; μ_θ(A_k, t_k, o), σ_k² I)

and the executed chunk is ``A_K``. ``σ_k`` is a fixed noise level per step or, with
``learn_sigma=True``, a learned per-step parameter (a state-independent Flow-Noise variant;
π_RL's Flow-Noise uses a small network of ``(A_k, t_k, o)``). The noise is added around the ODE
step as it is, as ReinFlow and Flow-Noise do: π_RL's Flow-SDE also corrects the drift so that
the SDE keeps the ODE's marginals, which this chain does not, so its chunks spread wider than
the deterministic policy's.

**Log-prob definition.** ``A_0 = z ~ N(0, I)`` does not depend on θ, so its density cancels in
every PPO / GRPO ratio and has no gradient: by default the log-prob is the density of the
transitions given ``A_0`` (``include_prior=False``). ``include_prior=True`` adds
``log N(A_0; 0, I)``, making it the joint density of the whole chain; ratios are unchanged.
The entropy is the matching closed form (Gaussian transitions with fixed covariance: the
conditional entropy does not depend on the means), ``Σ_k d/2 log(2πe σ_k²)`` (+ ``d/2 log(2πe)``
with the prior), ``d = H · action_dim``.

With ``σ_k → 0`` the chain is the deterministic ODE of the wrapped actor: :class:`FlowSDEActor`
adds no weights to it (it *holds* the wrapped actor, so an optimizer over either updates the
same tensors), and evaluating ``sde_actor.flow`` is evaluating the deterministic policy with the
fine-tuned weights.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, interaction_type
from tensordict.utils import NestedKey, unravel_key
from torch import distributions as d, nn

from torchrl_oes.modules.flow_matching import _CENTRAL_INTERACTION_TYPES, FlowMatchingActor

__all__ = ["FlowChainDistribution", "FlowSDEActor"]

_LOG_2PI_E = math.log(2 * math.pi * math.e)


def _gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    # the same expression as torch.distributions.Normal.log_prob, written once so that the
    # actor's forward and the loss's recomputation go through identical arithmetic
    return -((x - mean) ** 2) / (2 * scale**2) - scale.log() - 0.5 * math.log(2 * math.pi)


class FlowChainDistribution(d.Distribution):
    """The law of a stored denoising chain: a product of Gaussian transitions.

    Built by :meth:`FlowSDEActor.get_dist` from the transition means ``μ_k`` evaluated **along a
    stored chain** ``A_0 .. A_K`` (``μ_k = μ_θ(A_k, t_k, o)``): because each mean depends on the
    previous state, the object is the chain's density *at that chain* (what PPO's ratio needs),
    not a sampler. :meth:`log_prob` therefore takes that chain (it checks the conditioning
    states ``A_0 .. A_{K-1}`` are the stored ones); chains are sampled by
    :meth:`FlowSDEActor.forward`. The density covers the whole chunk, also the actions an episode
    that ends inside the chunk never ran: collection and update score the same thing, so PPO's ratio
    stays consistent, at the price of some ratio variance (the velocity net mixes the whole chunk,
    so the unexecuted part can't be masked out of the chain).

    Args:
        chain (torch.Tensor): the stored chain ``[*B, K+1, H, A]`` the means were computed along.
        means (torch.Tensor): ``μ_0 .. μ_{K-1}``, ``[*B, K, H, A]``.
        scales (torch.Tensor): ``σ_k``, broadcastable to ``means`` (e.g. ``[K, 1, 1]``).

    Keyword Args:
        include_prior (bool, optional): add ``log N(A_0; 0, I)`` to the log-prob (and its entropy).
            Defaults to ``False``.

    Examples:
        >>> chain = torch.randn(5, 4, 2, 3)  # B=5, K=3 steps, H=2, A=3
        >>> means = torch.zeros(5, 3, 2, 3)
        >>> dist = FlowChainDistribution(chain, means, torch.full((3, 1, 1), 0.5))
        >>> dist.log_prob(chain).shape, dist.entropy().shape
        (torch.Size([5]), torch.Size([5]))
    """

    arg_constraints: dict = {}
    has_rsample = False

    def __init__(
        self,
        chain: torch.Tensor,
        means: torch.Tensor,
        scales: torch.Tensor,
        *,
        include_prior: bool = False,
    ) -> None:
        if chain.ndim < 3 or means.shape[:-3] != chain.shape[:-3] or (
            means.shape[-3] + 1 != chain.shape[-3] or means.shape[-2:] != chain.shape[-2:]
        ):
            raise ValueError(
                f"FlowChainDistribution: chain {tuple(chain.shape)} must be [*B, K+1, H, A] for "
                f"means {tuple(means.shape)} [*B, K, H, A]."
            )
        self.chain = chain
        self.means = means
        self.scales = torch.broadcast_to(scales, means.shape[-3:])
        self.include_prior = bool(include_prior)
        super().__init__(
            batch_shape=means.shape[:-3], event_shape=chain.shape[-3:], validate_args=False
        )

    @property
    def num_steps(self) -> int:
        return self.means.shape[-3]

    def transition_log_prob(self, chain: torch.Tensor) -> torch.Tensor:
        """Per-step log-densities ``log N(A_{k+1}; μ_k, σ_k² I)``, ``[*B, K]`` (prior excluded)."""
        if chain.shape != self.chain.shape:
            raise ValueError(
                f"FlowChainDistribution.log_prob: got a chain of shape {tuple(chain.shape)}, "
                f"expected the stored chain's {tuple(self.chain.shape)}."
            )
        if chain is not self.chain and not torch.equal(chain[..., :-1, :, :], self.chain[..., :-1, :, :]):
            raise ValueError(
                "FlowChainDistribution.log_prob: the means were computed along another chain; "
                "this distribution scores only chains with the same A_0 .. A_{K-1} (call "
                "actor.get_dist(td) on a tensordict holding the chain to score)."
            )
        lp = _gaussian_log_prob(chain[..., 1:, :, :], self.means, self.scales)
        return lp.sum((-2, -1))

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """``Σ_k log N(A_{k+1}; μ_k, σ_k² I)`` (+ ``log N(A_0; 0, I)`` with the prior), ``[*B]``."""
        lp = self.transition_log_prob(value).sum(-1)
        if self.include_prior:
            z = value[..., 0, :, :]
            lp = lp + _gaussian_log_prob(z, torch.zeros_like(z), torch.ones_like(z)).sum((-2, -1))
        return lp

    def entropy(self) -> torch.Tensor:
        """Closed form: ``Σ_k Σ_dims (log σ_k + ½ log 2πe)`` (+ the prior's), ``[*B]``."""
        entropy = (self.scales.log() + 0.5 * _LOG_2PI_E).sum()
        if self.include_prior:
            entropy = entropy + 0.5 * _LOG_2PI_E * self.means.shape[-2] * self.means.shape[-1]
        return entropy.expand(self.batch_shape)

    def sample(self, sample_shape: torch.Size = torch.Size()) -> torch.Tensor:
        raise NotImplementedError(
            "FlowChainDistribution is the chain density along a stored chain; sample chains "
            "with FlowSDEActor.forward."
        )


class FlowSDEActor(TensorDictModuleBase):
    """A stochastic (SDE) sampler for a :class:`FlowMatchingActor`, usable by ``ClipPPOLoss``.

    Wraps an existing flow actor (no new velocity network: ``sde.flow is actor``). ``forward``
    samples ``A_0 = z`` and runs ``K`` Gaussian transitions ``A_{k+1} = μ_θ(A_k, t_k, o) + σ_k ξ_k``
    (see the module docstring), and writes

    * ``action_key`` (``"action"``): the chunk ``A_K``, ``[*B, H, A]``, normalized action units;
    * ``noise_key`` (``"flow_noise"``): ``A_0 = z``;
    * ``chain_key`` (``"flow_chain"``): the chain ``A_0 .. A_K``, ``[*B, K+1, H, A]``;
    * ``log_prob_key`` (``"action_log_prob"``, TorchRL 0.15's name): ``log π_θ(chain | o)``, ``[*B]``.

    TorchRL's :class:`~torchrl.objectives.ClipPPOLoss` uses it unchanged: it reads
    :attr:`log_prob_keys` (the stored log-prob) and :attr:`dist_sample_keys` (the chain, which
    the loss treats as "the action" whose log-prob it recomputes), and calls
    :meth:`get_dist` under its functional parameters; the returned
    :class:`FlowChainDistribution` has ``log_prob(chain)`` and a closed-form ``entropy()``.

    Exploration: under ``DETERMINISTIC`` / ``MODE`` / ``MEAN`` / ``MEDIAN``
    (``set_exploration_type``) both ``z`` and the transition noise are zero, so the chunk is
    the wrapped actor's deterministic chunk; otherwise (``RANDOM``, collectors) everything is
    sampled (from ``actor.generator`` when set).

    Args:
        actor (FlowMatchingActor): the flow policy whose weights are used (and trained).

    Keyword Args:
        sigma (float or sequence of float, optional): the per-step noise std ``σ_k`` in
            normalized action units, one value or ``K`` values. Defaults to ``0.05``.
        learn_sigma (bool, optional): learn ``log σ_k`` (a ``[K]`` parameter initialized at
            ``sigma``) instead of keeping it fixed. Defaults to ``False``.
        sigma_bounds (tuple of float, optional): ``(min, max)`` clamp of a learned ``σ_k``.
            Defaults to ``(1e-3, 1.0)``.
        include_prior (bool, optional): include ``log N(z; 0, I)`` in the log-prob (see the
            module docstring). Defaults to ``False``.
        chain_key (NestedKey, optional): where the chain is stored. Defaults to ``"flow_chain"``.
        log_prob_key (NestedKey, optional): where the log-prob is written. Defaults to
            ``"action_log_prob"``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_oes.modules import make_flow_actor
        >>> flow = make_flow_actor(3, 2, 4, hidden=16, depth=1, num_steps=5)
        >>> sde = FlowSDEActor(flow, sigma=0.1)
        >>> td = sde(TensorDict(observation=torch.randn(6, 3), batch_size=[6]))
        >>> td["flow_chain"].shape, td["action_log_prob"].shape
        (torch.Size([6, 6, 4, 2]), torch.Size([6]))
        >>> torch.equal(sde.get_dist(td).log_prob(td["flow_chain"]), td["action_log_prob"])
        True
    """

    def __init__(
        self,
        actor: FlowMatchingActor,
        *,
        sigma: float | Sequence[float] = 0.05,
        learn_sigma: bool = False,
        sigma_bounds: tuple[float, float] = (1e-3, 1.0),
        include_prior: bool = False,
        chain_key: NestedKey = "flow_chain",
        log_prob_key: NestedKey = "action_log_prob",
    ) -> None:
        super().__init__()
        if not isinstance(actor, FlowMatchingActor):
            raise TypeError(
                f"FlowSDEActor wraps a FlowMatchingActor, got {type(actor).__name__}."
            )
        num_steps = actor.num_steps
        sigma_t = torch.as_tensor(sigma, dtype=actor.action_loc.dtype, device=actor.action_loc.device).flatten()
        if sigma_t.numel() == 1:
            sigma_t = sigma_t.expand(num_steps).clone()
        if sigma_t.numel() != num_steps:
            raise ValueError(
                f"sigma must be one value or num_steps={num_steps} values, got {sigma_t.numel()}."
            )
        if not torch.isfinite(sigma_t).all() or (sigma_t <= 0).any():
            raise ValueError(
                f"sigma must be positive and finite (a zero-noise step has no density), got "
                f"{sigma_t.tolist()}."
            )
        low, high = (float(b) for b in sigma_bounds)
        if not 0 < low < high:
            raise ValueError(f"sigma_bounds must satisfy 0 < min < max, got {sigma_bounds}.")
        self.flow = actor
        self.learn_sigma = bool(learn_sigma)
        self.sigma_bounds = (low, high)
        self.include_prior = bool(include_prior)
        if self.learn_sigma:
            self.log_sigma = nn.Parameter(sigma_t.clamp(low, high).log())
        else:
            self.register_buffer("_sigma", sigma_t)
        self.chain_key = unravel_key(chain_key)
        self.log_prob_key = unravel_key(log_prob_key)
        self.in_keys = list(actor.in_keys)
        self.out_keys = [actor.action_key, actor.noise_key, self.chain_key, self.log_prob_key]

    # ------------------------------------------------------------------ what the losses read
    @property
    def log_prob_keys(self) -> list[NestedKey]:
        """Where the chain's log-prob is written (``ClipPPOLoss`` reads this)."""
        return [self.log_prob_key]

    @property
    def dist_sample_keys(self) -> list[NestedKey]:
        """The sample the log-prob scores: the chain (``ClipPPOLoss``'s "action" key)."""
        return [self.chain_key]

    @property
    def action_key(self) -> NestedKey:
        return self.flow.action_key

    @property
    def noise_key(self) -> NestedKey:
        return self.flow.noise_key

    # the env side (ActionScaling, evaluate_policy) reads these from the policy
    @property
    def action_loc(self) -> torch.Tensor:
        return self.flow.action_loc

    @property
    def action_scale(self) -> torch.Tensor:
        return self.flow.action_scale

    @property
    def chunk_size(self) -> int:
        return self.flow.chunk_size

    @property
    def num_steps(self) -> int:
        return self.flow.num_steps

    @property
    def sigma(self) -> torch.Tensor:
        """``σ_k``, ``[K]`` (with gradients when learned)."""
        if self.learn_sigma:
            low, high = self.sigma_bounds
            return self.log_sigma.clamp(math.log(low), math.log(high)).exp()
        return self._sigma

    # ------------------------------------------------------------------ the chain
    def _times(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        # the grid of FlowMatchingActor._integrate
        return torch.linspace(0.0, 1.0, self.flow.num_steps + 1, dtype=dtype, device=device)

    def _step_mean(self, a_t: torch.Tensor, t: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """``μ_θ(A_k, t_k, o)``: one step of the wrapped actor's integrator (same arithmetic)."""
        v = self.flow.action_expert
        dt = 1.0 / self.flow.num_steps
        if self.flow.integrator == "euler":
            return a_t + dt * v(a_t, t, features)
        a_mid = a_t + (0.5 * dt) * v(a_t, t, features)
        return a_t + dt * v(a_mid, t + 0.5 * dt, features)

    def _scales(self) -> torch.Tensor:
        return self.sigma.view(-1, 1, 1)

    def _features(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Size]:
        return self.flow.observation_features(self.flow.read_observation(tensordict))

    def transition_means(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``μ_θ(A_k, t_k, o)`` along the stored chain, ``[*B, K, H, A]``, with gradients."""
        features, batch_shape = self._features(tensordict)
        chain = tensordict.get(self.chain_key, default=None)
        if chain is None:
            raise KeyError(
                f"FlowSDEActor: missing chain key {self.chain_key!r} in the input tensordict "
                "(written by FlowSDEActor.forward)."
            )
        k, h, a = self.flow.num_steps, self.flow.chunk_size, self.flow.action_dim
        expected = (*batch_shape, k + 1, h, a)
        if tuple(chain.shape) != expected:
            raise ValueError(
                f"FlowSDEActor: chain {self.chain_key!r} has shape {tuple(chain.shape)}, expected "
                f"{expected} ([*batch, num_steps + 1, chunk_size, action_dim])."
            )
        flat = chain.reshape(-1, k + 1, h, a)
        times = self._times(flat.dtype, flat.device)
        n = flat.shape[0]
        # one call per step, on the same rows as forward: the means are bit-identical to the
        # ones forward sampled around when the batch is the same
        means = torch.stack(
            [self._step_mean(flat[:, i], times[i].expand(n), features) for i in range(k)], dim=1
        )
        return means.reshape(*batch_shape, k, h, a)

    def get_dist(self, tensordict: TensorDictBase) -> FlowChainDistribution:
        """The chain density along ``tensordict[chain_key]`` (what ``ClipPPOLoss`` calls)."""
        means = self.transition_means(tensordict)
        return FlowChainDistribution(
            tensordict.get(self.chain_key), means, self._scales(), include_prior=self.include_prior
        )

    def log_prob(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``log π_θ(chain | o)`` of the stored chain, ``[*B]``, with gradients."""
        return self.get_dist(tensordict).log_prob(tensordict.get(self.chain_key))

    def forward(
        self, tensordict: TensorDictBase, *, generator: torch.Generator | None = None
    ) -> TensorDictBase:
        """Samples a chain and writes the chunk, ``z``, the chain and its log-prob."""
        flow = self.flow
        features, batch_shape = self._features(tensordict)
        z = flow.sample_noise(batch_shape, device=features.device, generator=generator)
        k, h, a = flow.num_steps, flow.chunk_size, flow.action_dim
        flat_z = z.reshape(-1, h, a)
        n = flat_z.shape[0]
        central = interaction_type() in _CENTRAL_INTERACTION_TYPES
        generator = flow.generator if generator is None else generator
        scales = self._scales()
        times = self._times(flat_z.dtype, flat_z.device)
        states, means = [flat_z], []
        a_t = flat_z
        for i in range(k):
            mean = self._step_mean(a_t, times[i].expand(n), features)
            if central:
                a_t = mean
            else:
                xi = torch.randn(
                    mean.shape, dtype=mean.dtype, device=mean.device, generator=generator
                )
                a_t = mean + scales[i] * xi
            means.append(mean)
            states.append(a_t)
        chain = torch.stack(states, dim=1)
        lp = FlowChainDistribution(
            chain, torch.stack(means, dim=1), scales, include_prior=self.include_prior
        ).log_prob(chain)
        tensordict.set(flow.action_key, a_t.reshape(*batch_shape, h, a))
        tensordict.set(flow.noise_key, z)
        tensordict.set(self.chain_key, chain.reshape(*batch_shape, k + 1, h, a))
        tensordict.set(self.log_prob_key, lp.reshape(batch_shape))
        return tensordict

    def train(self, mode: bool = True) -> FlowSDEActor:
        super().train(mode)
        self.flow.train(mode)
        return self
