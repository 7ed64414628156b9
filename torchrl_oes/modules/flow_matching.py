"""Flow-matching action-chunk policy: ``π_θ(o, z)``, a chunk integrated from latent noise ``z``.

The policy generates an action chunk ``A`` (``H`` actions of size ``action_dim``) for an
observation ``o`` by integrating a learned velocity field from latent noise
(`Flow Matching for Generative Modeling <https://arxiv.org/abs/2210.02747>`_, Lipman et al.;
`Rectified Flow <https://arxiv.org/abs/2209.03003>`_, Liu et al.)::

    dA_t/dt = v_θ(A_t, t, enc(o)),   A_0 = z ~ N(0, I),   A = A_1

The actor writes both the chunk and the ``z`` that produced it, and
:meth:`FlowMatchingActor.regenerate` re-integrates the same ODE from the stored ``z`` with
gradients. This is the contract the Online-ES loss relies on (see ``docs/design.md``).
"""
from __future__ import annotations

import contextlib
import inspect
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, interaction_type
from tensordict.utils import NestedKey, unravel_key
from torch import nn

__all__ = [
    "DiTVelocityNet",
    "FlowMatchingActor",
    "MLPVelocityNet",
    "fit_normalization",
    "make_flow_actor",
    "sinusoidal_time_embedding",
]

_CHECKPOINT_FORMAT = "torchrl_oes.FlowMatchingActor/v1"

# Interaction types under which the latent is its prior's centre (mean = mode = median of
# N(0, I)), i.e. z = 0. Everything else (RANDOM, or no interaction type set) samples z.
_CENTRAL_INTERACTION_TYPES = frozenset(
    {
        InteractionType.DETERMINISTIC,
        InteractionType.MODE,
        InteractionType.MEAN,
        InteractionType.MEDIAN,
    }
)


def sinusoidal_time_embedding(
    t: torch.Tensor, dim: int, *, max_period: float = 10000.0, scale: float = 1000.0
) -> torch.Tensor:
    """Sinusoidal embedding of flow times ``t ∈ [0, 1]`` (transformer / DDPM style).

    Args:
        t (torch.Tensor): flow times, shape ``[N]``.
        dim (int): embedding size (even).

    Keyword Args:
        max_period (float, optional): longest period of the sinusoids. Defaults to ``10000``.
        scale (float, optional): ``t`` is multiplied by ``scale`` first, so that ``[0, 1]`` spans
            the frequencies as the integer steps of a diffusion model would. Defaults to ``1000``.

    Returns:
        ``[N, dim]`` tensor ``[cos(scale·t·f_i), sin(scale·t·f_i)]``.

    Examples:
        >>> sinusoidal_time_embedding(torch.tensor([0.0, 0.5]), 8).shape
        torch.Size([2, 8])
    """
    if dim % 2:
        raise ValueError(f"time embedding dim must be even, got {dim}.")
    half = dim // 2
    # computed in float32 whatever t's dtype (t * 1000 and its high frequencies lose the time signal
    # in bfloat16 / float16), then returned in t's floating dtype
    out_dtype = t.dtype if t.is_floating_point() else torch.get_default_dtype()
    freqs = torch.exp(
        -math.log(max_period)
        * torch.arange(half, dtype=torch.float32, device=t.device)
        / half
    )
    args = (t.float() * scale).unsqueeze(-1) * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1).to(out_dtype)


@contextlib.contextmanager
def _autocast_off(device_type: str) -> Iterator[None]:
    """``torch.autocast`` switched off for ``device_type`` when it is on (a no-op otherwise)."""
    if device_type in ("cpu", "cuda") and torch.is_autocast_enabled(device_type):
        with torch.autocast(device_type=device_type, enabled=False):
            yield
    else:
        yield


class MLPVelocityNet(nn.Module):
    """MLP velocity field ``v(a_t, t, obs_feat)`` over a whole action chunk.

    The chunk is flattened, concatenated with a sinusoidal embedding of ``t`` and the
    observation features, and mapped by an MLP to a velocity chunk of the same shape.

    Args:
        obs_dim (int): size of the observation features the net is conditioned on (the
            encoder's output size; the observation size for state observations).
        action_dim (int): size of one action.
        chunk_size (int): number of actions ``H`` in a chunk.

    Keyword Args:
        hidden (int, optional): hidden width. Defaults to ``256``.
        depth (int, optional): number of hidden layers. Defaults to ``3``.
        time_embed_dim (int, optional): size of the sinusoidal time embedding. Defaults to ``64``.

    Examples:
        >>> net = MLPVelocityNet(4, 2, 8, hidden=32, depth=2)
        >>> net(torch.randn(5, 8, 2), torch.rand(5), torch.randn(5, 4)).shape
        torch.Size([5, 8, 2])
    """

    kind = "mlp"

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        chunk_size: int,
        *,
        hidden: int = 256,
        depth: int = 3,
        time_embed_dim: int = 64,
    ) -> None:
        super().__init__()
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}.")
        self.config = {
            "kind": self.kind,
            "obs_dim": int(obs_dim),
            "action_dim": int(action_dim),
            "chunk_size": int(chunk_size),
            "hidden": int(hidden),
            "depth": int(depth),
            "time_embed_dim": int(time_embed_dim),
        }
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.chunk_size = chunk_size
        self.time_embed_dim = time_embed_dim
        layers: list[nn.Module] = []
        in_dim = chunk_size * action_dim + time_embed_dim + obs_dim
        for _ in range(depth):
            layers += [nn.Linear(in_dim, hidden), nn.SiLU()]
            in_dim = hidden
        layers.append(nn.Linear(in_dim, chunk_size * action_dim))
        self.mlp = nn.Sequential(*layers)

    def forward(
        self, a_t: torch.Tensor, t: torch.Tensor, obs_feat: torch.Tensor
    ) -> torch.Tensor:
        """Velocity ``[N, H, A]`` at chunk ``a_t [N, H, A]``, time ``t [N]``, features ``[N, D]``."""
        n = a_t.shape[0]
        x = torch.cat(
            [
                a_t.flatten(1),  # not reshape(n, -1): n may be 0
                sinusoidal_time_embedding(t, self.time_embed_dim),
                obs_feat,
            ],
            dim=-1,
        )
        return self.mlp(x).reshape(n, self.chunk_size, self.action_dim)


def _rows(x: torch.Tensor) -> torch.Tensor:
    """``x [N, ...]`` as ``[N, D]``; unlike ``reshape(N, -1)`` also for ``N = 0``."""
    return x.reshape(x.shape[0], math.prod(x.shape[1:]))


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class _DiTBlock(nn.Module):
    """Self-attention + MLP block with adaLN-Zero conditioning (Peebles & Xie, DiT)."""

    def __init__(self, width: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        if width % num_heads:
            raise ValueError(f"width ({width}) must be divisible by num_heads ({num_heads}).")
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(width, int(width * mlp_ratio)),
            nn.GELU(approximate="tanh"),
            nn.Linear(int(width * mlp_ratio), width),
        )
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))
        nn.init.zeros_(self.ada[-1].weight)
        nn.init.zeros_(self.ada[-1].bias)

    def _attention(self, x: torch.Tensor) -> torch.Tensor:
        # Written out (no nn.MultiheadAttention / fused SDPA): fused kernels are picked by
        # grad mode, and forward (no grad) and regenerate (grad) must run the same kernels.
        n, length, width = x.shape
        head_dim = width // self.num_heads
        q, k, v = (
            self.qkv(x)
            .reshape(n, length, 3, self.num_heads, head_dim)
            .permute(2, 0, 3, 1, 4)
        )
        weights = torch.softmax((q @ k.transpose(-2, -1)) * head_dim**-0.5, dim=-1)
        out = (weights @ v).transpose(1, 2).reshape(n, length, width)
        return self.proj(out)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = (
            self.ada(cond).unsqueeze(1).chunk(6, dim=-1)
        )
        x = x + gate1 * self._attention(_modulate(self.norm1(x), shift1, scale1))
        x = x + gate2 * self.mlp(_modulate(self.norm2(x), shift2, scale2))
        return x


class DiTVelocityNet(nn.Module):
    """Small diffusion-transformer velocity field over the chunk's action tokens.

    Tokens: one observation token (a projection of the observation features) followed by the
    ``H`` action tokens (a projection of each action of ``a_t`` plus a learned position
    embedding). Each block is self-attention over all ``H + 1`` tokens (so every action token
    attends to the observation token) and an MLP, both conditioned by adaLN-Zero on
    ``embed(t) + proj(obs_feat)``. The velocity is read from the action tokens.

    adaLN-Zero initialization (as in DiT): every block starts as the identity and the output
    layer at zero, so a fresh net predicts ``v = 0``.

    Args:
        obs_dim (int): size of the observation features.
        action_dim (int): size of one action.
        chunk_size (int): number of actions ``H`` in a chunk.

    Keyword Args:
        width (int, optional): token width. Defaults to ``64``.
        depth (int, optional): number of transformer blocks. Defaults to ``2``.
        num_heads (int, optional): attention heads. Defaults to ``4``.
        time_embed_dim (int, optional): size of the sinusoidal time embedding. Defaults to ``64``.
        mlp_ratio (int, optional): MLP hidden width as a multiple of ``width``. Defaults to ``4``.

    Examples:
        >>> net = DiTVelocityNet(4, 2, 8, width=32, num_heads=2)
        >>> net(torch.randn(5, 8, 2), torch.rand(5), torch.randn(5, 4)).shape
        torch.Size([5, 8, 2])
    """

    kind = "dit"

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        chunk_size: int,
        *,
        width: int = 64,
        depth: int = 2,
        num_heads: int = 4,
        time_embed_dim: int = 64,
        mlp_ratio: float = 4,
    ) -> None:
        super().__init__()
        mlp_ratio = float(mlp_ratio)
        if not (math.isfinite(mlp_ratio) and int(width * mlp_ratio) >= 1):
            raise ValueError(
                f"mlp_ratio={mlp_ratio} gives a hidden MLP width int(width * mlp_ratio) < 1 (width={width})."
            )
        self.config = {
            "kind": self.kind,
            "obs_dim": int(obs_dim),
            "action_dim": int(action_dim),
            "chunk_size": int(chunk_size),
            "width": int(width),
            "depth": int(depth),
            "num_heads": int(num_heads),
            "time_embed_dim": int(time_embed_dim),
            "mlp_ratio": int(mlp_ratio) if mlp_ratio.is_integer() else mlp_ratio,
        }
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.chunk_size = chunk_size
        self.time_embed_dim = time_embed_dim
        self.action_in = nn.Linear(action_dim, width)
        self.pos_embed = nn.Parameter(torch.randn(chunk_size, width) * 0.02)
        self.obs_token = nn.Linear(obs_dim, width)
        self.obs_cond = nn.Linear(obs_dim, width)
        self.time_mlp = nn.Sequential(
            nn.Linear(time_embed_dim, width), nn.SiLU(), nn.Linear(width, width)
        )
        self.blocks = nn.ModuleList(
            _DiTBlock(width, num_heads, mlp_ratio) for _ in range(depth)
        )
        self.norm_out = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ada_out = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.action_out = nn.Linear(width, action_dim)
        for layer in (self.ada_out[-1], self.action_out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(
        self, a_t: torch.Tensor, t: torch.Tensor, obs_feat: torch.Tensor
    ) -> torch.Tensor:
        """Velocity ``[N, H, A]`` at chunk ``a_t [N, H, A]``, time ``t [N]``, features ``[N, D]``."""
        cond = self.time_mlp(
            sinusoidal_time_embedding(t, self.time_embed_dim)
        ) + self.obs_cond(obs_feat)
        tokens = torch.cat(
            [
                self.obs_token(obs_feat).unsqueeze(1),
                self.action_in(a_t) + self.pos_embed,
            ],
            dim=1,
        )
        for block in self.blocks:
            tokens = block(tokens, cond)
        shift, scale = self.ada_out(cond).unsqueeze(1).chunk(2, dim=-1)
        return self.action_out(_modulate(self.norm_out(tokens[:, 1:]), shift, scale))


_VELOCITY_NETS: dict[str, type[nn.Module]] = {
    MLPVelocityNet.kind: MLPVelocityNet,
    DiTVelocityNet.kind: DiTVelocityNet,
}


def _as_buffer(
    value: torch.Tensor | float | Sequence[float] | None,
    shape: Sequence[int],
    default: float,
    name: str,
) -> torch.Tensor:
    if value is None:
        return torch.full(tuple(shape), float(default))
    tensor = torch.as_tensor(value, dtype=torch.get_default_dtype()).clone()
    try:
        return torch.broadcast_to(tensor, tuple(shape)).clone()
    except RuntimeError as err:
        raise ValueError(
            f"{name} of shape {tuple(tensor.shape)} does not broadcast to {tuple(shape)}."
        ) from err


def _qualname(obj: Any) -> str:
    cls = type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


class FlowMatchingActor(TensorDictModuleBase):
    """Flow-matching action-chunk policy ``τ = π_θ(o, z)`` with a regenerable latent.

    ``forward`` reads the observation, samples ``z ~ N(0, I)`` of shape
    ``[*B, H, action_dim]``, integrates ``dA/dt = v(A_t, t, enc(norm(o)))`` from ``A_0 = z``
    over ``t ∈ [0, 1]`` with ``num_steps`` fixed steps and writes the chunk ``A_1`` (in the
    **normalized** action space, ``a_norm = (a_env - action_loc) / action_scale``) to
    ``action_key`` and ``z`` to ``noise_key``. :meth:`regenerate` runs the same integration
    (the same code, :meth:`_integrate`) from the stored ``z`` with gradients, so its output is
    bit-identical (``torch.equal``) to the chunk ``forward`` wrote for the same batch and
    parameters.

    Observations: the ``in_keys`` entries are read and, if there are several, concatenated
    along the last dim. An observation has event shape ``obs_shape`` (``(obs_dim,)`` for an
    ``int`` ``obs_dim``); all leading dims are batch dims (``[]``, ``[B]``, ``[B, T]``, ...),
    flattened internally. It is normalized with ``obs_loc`` / ``obs_scale`` and passed through
    the frozen ``encoder`` (identity when ``None``) to get the features the velocity net is
    conditioned on.

    Exploration (``tensordict.nn.interaction_type`` / ``torchrl.envs.set_exploration_type``):
    the latent ``z`` is the policy's only stochasticity. Under ``DETERMINISTIC`` (and ``MODE``,
    ``MEAN``, ``MEDIAN``) the actor uses ``z = 0``, the centre of the latent prior, like TorchRL's
    ``DiffusionActor``; the chunk is repeatable, but it is the image of the latent mode, not
    the mode of the action distribution. Under ``RANDOM`` or when no interaction type is set
    (TorchRL collectors use ``RANDOM``) ``z`` is sampled. In both cases ``z`` is written to
    ``noise_key`` so that :meth:`regenerate` works.

    Only the velocity network (:attr:`action_expert`) is trainable: the encoder's parameters
    are frozen (``requires_grad=False``), it is kept in eval mode and run without gradients.

    Args:
        velocity_network (nn.Module): ``v(a_t [N, H, A], t [N], obs_feat [N, D]) -> [N, H, A]``,
            e.g. :class:`MLPVelocityNet` or :class:`DiTVelocityNet`.

    Keyword Args:
        obs_dim (int or sequence of int): observation size, or the event shape of the
            observation (e.g. ``(3, 64, 64)`` for images, with an ``encoder``).
        action_dim (int): size of one action.
        chunk_size (int): number of actions ``H`` per chunk.
        num_steps (int, optional): integration steps ``K``. Defaults to ``10``.
        integrator (str, optional): ``"euler"`` or ``"midpoint"`` (two velocity evaluations per
            step). Defaults to ``"euler"``.
        in_keys (list of NestedKey, optional): observation entries. Defaults to
            ``["observation"]``.
        action_key (NestedKey, optional): where the chunk is written. Defaults to ``"action"``.
        noise_key (NestedKey, optional): where ``z`` is written. Defaults to ``"flow_noise"``.
        encoder (nn.Module, optional): frozen map ``[N, *obs_shape] -> [N, D]`` applied to the
            normalized observation. ``None`` (default) uses the normalized observation itself.
        obs_loc, obs_scale (tensor or float, optional): observation normalization,
            ``(obs - obs_loc) / obs_scale``, broadcast to ``obs_shape``. Default ``0`` / ``1``.
        action_loc, action_scale (tensor or float, optional): action normalization, shape
            ``[action_dim]``. Default ``0`` / ``1``. See :func:`fit_normalization`.
        mirror_noise (bool, optional): if ``True``, rows ``2i`` and ``2i + 1`` of the flattened
            batch get the same ``z`` (for mirrored perturbation pairs ``±ε``); with an odd count
            the last row has its own ``z``. Defaults to ``False``.
        generator (torch.Generator, optional): generator for ``z`` (must be on the
            observation's device); also settable as ``actor.generator`` or per call. Defaults
            to the global RNG.
        validate_inputs (bool, optional): check observation shape and finiteness on every call
            (one device sync). Defaults to ``True``.

    Examples:
        >>> from tensordict import TensorDict
        >>> actor = make_flow_actor(obs_dim=3, action_dim=2, chunk_size=4, hidden=32)
        >>> td = actor(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))
        >>> td["action"].shape, td["flow_noise"].shape
        (torch.Size([5, 4, 2]), torch.Size([5, 4, 2]))
        >>> torch.equal(actor.regenerate(td), td["action"])
        True
    """

    def __init__(
        self,
        velocity_network: nn.Module,
        *,
        obs_dim: int | Sequence[int],
        action_dim: int,
        chunk_size: int,
        num_steps: int = 10,
        integrator: Literal["euler", "midpoint"] = "euler",
        in_keys: Sequence[NestedKey] | None = None,
        action_key: NestedKey = "action",
        noise_key: NestedKey = "flow_noise",
        encoder: nn.Module | None = None,
        obs_loc: torch.Tensor | float | None = None,
        obs_scale: torch.Tensor | float | None = None,
        action_loc: torch.Tensor | float | None = None,
        action_scale: torch.Tensor | float | None = None,
        mirror_noise: bool = False,
        generator: torch.Generator | None = None,
        validate_inputs: bool = True,
    ) -> None:
        super().__init__()
        if integrator not in ("euler", "midpoint"):
            raise ValueError(
                f"integrator must be 'euler' or 'midpoint', got {integrator!r}."
            )
        if int(num_steps) < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}.")
        if in_keys is None:
            in_keys = ["observation"]
        if isinstance(in_keys, (str, tuple)):
            in_keys = [in_keys]
        self.in_keys = list(in_keys)
        if not self.in_keys:
            raise ValueError("in_keys must name at least one observation entry.")
        self.action_key = unravel_key(action_key)
        self.noise_key = unravel_key(noise_key)
        self.out_keys = [self.action_key, self.noise_key]

        self.obs_shape = (
            (int(obs_dim),)
            if isinstance(obs_dim, int)
            else tuple(int(d) for d in obs_dim)
        )
        if len(self.in_keys) > 1 and len(self.obs_shape) != 1:
            raise ValueError(
                "several in_keys are concatenated along the last dim: obs_dim must be an int, "
                f"got {obs_dim}."
            )
        self.obs_dim = self.obs_shape[-1] if len(self.obs_shape) == 1 else self.obs_shape
        self.action_dim = int(action_dim)
        self.chunk_size = int(chunk_size)
        self.num_steps = int(num_steps)
        self.integrator = integrator
        self.mirror_noise = bool(mirror_noise)
        self.generator = generator
        self.validate_inputs = bool(validate_inputs)

        self.action_expert = velocity_network
        self.encoder = encoder
        if encoder is not None:
            encoder.requires_grad_(False)
            encoder.eval()

        self.register_buffer(
            "obs_loc", _as_buffer(obs_loc, self.obs_shape, 0.0, "obs_loc")
        )
        self.register_buffer(
            "obs_scale", _as_buffer(obs_scale, self.obs_shape, 1.0, "obs_scale")
        )
        self.register_buffer(
            "action_loc", _as_buffer(action_loc, (self.action_dim,), 0.0, "action_loc")
        )
        self.register_buffer(
            "action_scale",
            _as_buffer(action_scale, (self.action_dim,), 1.0, "action_scale"),
        )
        if (self.obs_scale <= 0).any() or (self.action_scale <= 0).any():
            raise ValueError("obs_scale and action_scale must be positive.")

    # ------------------------------------------------------------------ normalization
    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """``(obs - obs_loc) / obs_scale`` (cast to the buffers' dtype)."""
        return (obs.to(self.obs_loc.dtype) - self.obs_loc) / self.obs_scale

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        """Env units → normalized: ``(a - action_loc) / action_scale`` (``[..., action_dim]``)."""
        return (action - self.action_loc) / self.action_scale

    def unnormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        """Normalized → env units: ``a * action_scale + action_loc`` (what ``ActionScaling`` does)."""
        return action * self.action_scale + self.action_loc

    # ------------------------------------------------------------------ observation path
    def read_observation(
        self, tensordict: TensorDictBase, keys: Sequence[NestedKey] | None = None
    ) -> torch.Tensor:
        """Reads the observation entries (``in_keys`` or ``keys``), concatenated along the last dim.

        Raises:
            KeyError: naming the missing entry.
        """
        keys = self.in_keys if keys is None else list(keys)
        tensors = []
        for key in keys:
            value = tensordict.get(key, default=None)
            if value is None:
                raise KeyError(
                    f"FlowMatchingActor: missing observation key {key!r} in the input "
                    f"tensordict (in_keys={self.in_keys}); it has keys "
                    f"{sorted(map(str, tensordict.keys(True, True)))[:20]}."
                )
            if len(keys) > 1 and value.ndim == 0:
                raise ValueError(
                    f"FlowMatchingActor: observation {key!r} must have a feature dim."
                )
            tensors.append(value)
        if len(tensors) == 1:
            return tensors[0]
        try:
            return torch.cat(tensors, dim=-1)
        except RuntimeError as err:
            raise ValueError(
                f"FlowMatchingActor: the observations {keys} must share their batch dims to be "
                f"concatenated, got shapes {[tuple(t.shape) for t in tensors]}."
            ) from err

    def observation_features(
        self, obs: torch.Tensor, keys: Sequence[NestedKey] | None = None
    ) -> tuple[torch.Tensor, torch.Size]:
        """Checks, normalizes and encodes an observation tensor.

        Args:
            obs (torch.Tensor): ``[*B, *obs_shape]`` observation (the ``in_keys`` entries,
                concatenated).
            keys (list of NestedKey, optional): the entries ``obs`` was read from, named in
                the errors (e.g. a loss's renamed observation keys). Defaults to ``in_keys``.

        Returns:
            ``(features [N, D], batch_shape)`` with ``N = prod(batch_shape)``.
        """
        n_event = len(self.obs_shape)
        if self.validate_inputs:
            if obs.ndim < n_event or tuple(obs.shape[obs.ndim - n_event :]) != self.obs_shape:
                got = tuple(obs.shape[obs.ndim - n_event :]) if obs.ndim >= n_event else tuple(obs.shape)
                if n_event == 1:
                    raise ValueError(
                        f"FlowMatchingActor: observation {self._obs_name(keys)} has last dim "
                        f"{obs.shape[-1] if obs.ndim else '(none: 0-dim tensor)'}, expected "
                        f"obs_dim={self.obs_shape[0]} (full shape {tuple(obs.shape)})."
                    )
                raise ValueError(
                    f"FlowMatchingActor: observation {self._obs_name(keys)} has event shape {got}, "
                    f"expected obs shape {self.obs_shape} (full shape {tuple(obs.shape)})."
                )
            if obs.is_floating_point() and not torch.isfinite(obs).all():
                raise ValueError(
                    f"FlowMatchingActor: observation {self._obs_name(keys)} contains NaN or inf "
                    f"values (shape {tuple(obs.shape)})."
                )
        batch_shape = obs.shape[: obs.ndim - n_event]
        flat = self.normalize_obs(obs.reshape(-1, *self.obs_shape))
        if self.encoder is None:
            return _rows(flat), batch_shape
        with torch.no_grad():
            features = self.encoder(flat)
        return _rows(features), batch_shape

    def _obs_name(self, keys: Sequence[NestedKey] | None = None) -> str:
        keys = self.in_keys if keys is None else list(keys)
        return repr(keys[0]) if len(keys) == 1 else repr(keys)

    # ------------------------------------------------------------------ integration
    def _integrate(self, z: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """Integrates the flow ODE from ``A_0 = z [N, H, A]`` to ``A_1`` (the shared code path)."""
        n = z.shape[0]
        dt = 1.0 / self.num_steps
        times = torch.linspace(0.0, 1.0, self.num_steps + 1, dtype=z.dtype, device=z.device)
        a_t = z
        v = self.action_expert
        for k in range(self.num_steps):
            t = times[k].expand(n)
            if self.integrator == "euler":
                a_t = a_t + dt * v(a_t, t, features)
            else:
                a_mid = a_t + (0.5 * dt) * v(a_t, t, features)
                a_t = a_t + dt * v(a_mid, t + 0.5 * dt, features)
        return a_t

    def _chunk_from_noise(
        self, z: torch.Tensor, features: torch.Tensor, batch_shape: torch.Size
    ) -> torch.Tensor:
        event = (self.chunk_size, self.action_dim)
        chunk = self._integrate(z.reshape(-1, *event), features)
        return chunk.reshape(*batch_shape, *event)

    def sample_noise(
        self,
        batch_shape: Sequence[int],
        *,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Latent ``z`` of shape ``[*batch_shape, H, action_dim]`` for the current interaction type.

        ``z = 0`` under ``DETERMINISTIC`` / ``MODE`` / ``MEAN`` / ``MEDIAN``, ``N(0, I)`` otherwise;
        with ``mirror_noise`` rows ``2i`` and ``2i + 1`` of the flattened batch are equal (the rows
        :class:`~torchrl_oes.transforms.TrajectoryPerturbation` mirrors; for a 1-D batch, of the
        batch dim).
        """
        batch_shape = tuple(batch_shape)
        event = (self.chunk_size, self.action_dim)
        dtype = self.action_loc.dtype
        device = self.action_loc.device if device is None else device
        if interaction_type() in _CENTRAL_INTERACTION_TYPES:
            return torch.zeros(*batch_shape, *event, dtype=dtype, device=device)
        generator = self.generator if generator is None else generator
        if self.mirror_noise and batch_shape:
            rows = math.prod(batch_shape)
            half = torch.randn((rows + 1) // 2, *event, dtype=dtype, device=device, generator=generator)
            return half.repeat_interleave(2, dim=0)[:rows].reshape(*batch_shape, *event)
        return torch.randn(
            *batch_shape, *event, dtype=dtype, device=device, generator=generator
        )

    # ------------------------------------------------------------------ public API
    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        generator: torch.Generator | None = None,
    ) -> TensorDictBase:
        """Samples ``z``, integrates the chunk and writes ``action_key`` and ``noise_key``.

        Args:
            tensordict (TensorDictBase): input with the ``in_keys`` entries.

        Keyword Args:
            generator (torch.Generator, optional): overrides :attr:`generator` for this call.

        Returns:
            ``tensordict``, updated in place.
        """
        with _autocast_off(self.action_loc.device.type):
            features, batch_shape = self.observation_features(self.read_observation(tensordict))
            z = self.sample_noise(batch_shape, device=features.device, generator=generator)
            chunk = self._chunk_from_noise(z, features, batch_shape)
        tensordict.set(self.action_key, chunk)
        tensordict.set(self.noise_key, z)
        return tensordict

    def regenerate(
        self, tensordict: TensorDictBase, noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Recomputes the chunk ``π_θ(o, z)`` from the observation and the stored ``z``, with gradients.

        Bit-identical to what :meth:`forward` wrote for the same batch and parameters (same
        code path; both run with ``torch.autocast`` off, so an AMP training step regenerates the
        chunk a collector made without it, in the parameters' dtype). A custom velocity network
        must be deterministic for this: an active ``nn.Dropout`` (train mode) would draw anew (the
        MLP and DiT nets have none; only the encoder is held in eval mode). Results for a row
        computed inside batches of different sizes agree to float rounding only (matmul kernels may
        change with the batch size).

        Args:
            tensordict (TensorDictBase): with the ``in_keys`` entries and, unless ``noise`` is
                given, ``noise_key``.
            noise (torch.Tensor, optional): ``z`` to use instead of ``tensordict[noise_key]``.

        Returns:
            the chunk, ``[*B, H, action_dim]``, normalized action space.
        """
        with _autocast_off(self.action_loc.device.type):
            return self._regenerate(tensordict, noise)

    def _regenerate(self, tensordict: TensorDictBase, noise: torch.Tensor | None) -> torch.Tensor:
        features, batch_shape = self.observation_features(self.read_observation(tensordict))
        name = "the noise argument"
        if noise is None:
            name = f"noise {self.noise_key!r}"
            noise = tensordict.get(self.noise_key, default=None)
            if noise is None:
                raise KeyError(
                    f"FlowMatchingActor.regenerate: missing noise key {self.noise_key!r} in the "
                    "input tensordict (the latent z written by forward)."
                )
        expected = (*batch_shape, self.chunk_size, self.action_dim)
        if tuple(noise.shape) != expected:
            raise ValueError(
                f"FlowMatchingActor.regenerate: {name} has shape "
                f"{tuple(noise.shape)}, expected {expected} ([*batch, chunk_size, action_dim])."
            )
        ref = self.action_loc
        if noise.dtype != ref.dtype or noise.device != ref.device:
            raise ValueError(
                f"FlowMatchingActor.regenerate: {name} is {noise.dtype} on "
                f"{noise.device}, the actor is {ref.dtype} on {ref.device}: move one to the other."
            )
        return self._chunk_from_noise(noise, features, batch_shape)

    def train(self, mode: bool = True) -> FlowMatchingActor:
        super().train(mode)
        if self.encoder is not None:
            self.encoder.eval()
        return self

    # ------------------------------------------------------------------ checkpoints
    def get_config(self) -> dict[str, Any]:
        """The constructor configuration (without weights / normalization), as plain data."""
        net = self.action_expert
        net_config = dict(getattr(net, "config", {}) or {})
        if net_config.get("kind") not in _VELOCITY_NETS:
            net_config = {"kind": "custom", "class": _qualname(net)}
        return {
            "obs_dim": list(self.obs_shape) if len(self.obs_shape) > 1 else self.obs_shape[0],
            "action_dim": self.action_dim,
            "chunk_size": self.chunk_size,
            "num_steps": self.num_steps,
            "integrator": self.integrator,
            "in_keys": list(self.in_keys),
            "action_key": self.action_key,
            "noise_key": self.noise_key,
            "mirror_noise": self.mirror_noise,
            "validate_inputs": self.validate_inputs,
            "velocity_network": net_config,
            "encoder": None if self.encoder is None else _qualname(self.encoder),
        }

    def save_checkpoint(
        self, path: str | Path, extra: dict[str, Any] | None = None
    ) -> None:
        """Saves weights, normalization buffers and config as a plain dict (``torch.save``).

        Args:
            path (str or Path): destination file.
            extra (dict, optional): anything else to keep (step, metrics, ...), read back as
                ``actor.checkpoint_extra`` by :meth:`load_checkpoint`.

        Examples:
            >>> import tempfile, os
            >>> actor = make_flow_actor(3, 2, 4, hidden=16, depth=1)
            >>> path = os.path.join(tempfile.mkdtemp(), "actor.pt")
            >>> actor.save_checkpoint(path, extra={"step": 7})
            >>> FlowMatchingActor.load_checkpoint(path).checkpoint_extra
            {'step': 7}
        """
        state_dict = {k: v.detach().cpu() for k, v in self.state_dict().items()}
        torch.save(
            {
                "format": _CHECKPOINT_FORMAT,
                "config": self.get_config(),
                "state_dict": state_dict,
                "extra": {} if extra is None else dict(extra),
            },
            path,
        )

    @classmethod
    def load_checkpoint(
        cls,
        path: str | Path,
        *,
        velocity_network: nn.Module | None = None,
        encoder: nn.Module | None = None,
        map_location: torch.device | str | None = "cpu",
        weights_only: bool = True,
    ) -> FlowMatchingActor:
        """Rebuilds an actor from :meth:`save_checkpoint` without knowing its architecture.

        Args:
            path (str or Path): checkpoint file.

        Keyword Args:
            velocity_network (nn.Module, optional): required only for a custom (not ``"mlp"`` /
                ``"dit"``) velocity net; its weights are then loaded from the checkpoint.
            encoder (nn.Module, optional): required when the actor was saved with an encoder.
            map_location (optional): passed to ``torch.load``. Defaults to ``"cpu"``.
            weights_only (bool, optional): passed to ``torch.load``; set ``False`` if ``extra``
                holds arbitrary objects. Defaults to ``True``.

        Returns:
            the actor; the checkpoint's ``extra`` dict is ``actor.checkpoint_extra``.
        """
        ckpt = torch.load(path, map_location=map_location, weights_only=weights_only)
        if not isinstance(ckpt, dict) or ckpt.get("format") != _CHECKPOINT_FORMAT:
            raise ValueError(
                f"{path} is not a FlowMatchingActor checkpoint (format "
                f"{ckpt.get('format') if isinstance(ckpt, dict) else type(ckpt)!r}, expected "
                f"{_CHECKPOINT_FORMAT!r})."
            )
        config = dict(ckpt["config"])
        net_config = dict(config.pop("velocity_network"))
        encoder_name = config.pop("encoder")
        if velocity_network is None:
            kind = net_config.pop("kind")
            if kind not in _VELOCITY_NETS:
                raise ValueError(
                    f"checkpoint {path} has a custom velocity network ({net_config.get('class')}); "
                    "pass it as velocity_network=..."
                )
            velocity_network = _VELOCITY_NETS[kind](**net_config)
        if encoder_name is not None and encoder is None:
            raise ValueError(
                f"checkpoint {path} was saved with an encoder ({encoder_name}); pass it as "
                "encoder=..."
            )
        actor = cls(velocity_network, encoder=encoder, **config)
        ref = ckpt["state_dict"].get("action_loc")
        if isinstance(ref, torch.Tensor):
            # built in the default dtype on the CPU: take the saved weights' dtype and the device
            # map_location put them on (a float64 actor stays float64, "cuda" gives a CUDA actor)
            actor.to(device=ref.device, dtype=ref.dtype)
        actor.load_state_dict(ckpt["state_dict"])
        actor.checkpoint_extra = ckpt.get("extra", {})
        return actor


def make_flow_actor(
    obs_dim: int | Sequence[int],
    action_dim: int,
    chunk_size: int,
    net: Literal["mlp", "dit"] = "mlp",
    *,
    feature_dim: int | None = None,
    **kwargs: Any,
) -> FlowMatchingActor:
    """Builds a :class:`FlowMatchingActor` with a :class:`MLPVelocityNet` or :class:`DiTVelocityNet`.

    Args:
        obs_dim (int or sequence of int): observation size (or event shape, with an encoder).
        action_dim (int): size of one action.
        chunk_size (int): actions per chunk.
        net (str, optional): ``"mlp"`` (default) or ``"dit"``.

    Keyword Args:
        feature_dim (int, optional): size of the features the velocity net sees; defaults to
            ``obs_dim`` (needed when an ``encoder`` changes it).
        **kwargs: keyword arguments of the velocity net (``hidden``, ``depth``, ``width``,
            ``num_heads``, ``time_embed_dim``, ``mlp_ratio``) go to the net, the rest to
            :class:`FlowMatchingActor`.

    Examples:
        >>> actor = make_flow_actor(3, 2, 4, net="dit", width=32, num_heads=2, num_steps=5)
        >>> type(actor.action_expert).__name__
        'DiTVelocityNet'
    """
    if net not in _VELOCITY_NETS:
        raise ValueError(f"net must be one of {sorted(_VELOCITY_NETS)}, got {net!r}.")
    net_cls = _VELOCITY_NETS[net]
    net_params = set(inspect.signature(net_cls.__init__).parameters) - {
        "self", "obs_dim", "action_dim", "chunk_size",
    }
    net_kwargs = {k: kwargs.pop(k) for k in list(kwargs) if k in net_params}
    if feature_dim is None:
        if not isinstance(obs_dim, int):
            raise ValueError(
                "feature_dim is required when obs_dim is a shape (the encoder's output size)."
            )
        feature_dim = obs_dim
    velocity_network = net_cls(feature_dim, action_dim, chunk_size, **net_kwargs)
    return FlowMatchingActor(
        velocity_network,
        obs_dim=obs_dim,
        action_dim=action_dim,
        chunk_size=chunk_size,
        **kwargs,
    )


@torch.no_grad()
def fit_normalization(
    actor: FlowMatchingActor,
    observations: torch.Tensor | None,
    actions: torch.Tensor | None,
    *,
    min_scale: float = 1e-3,
) -> FlowMatchingActor:
    """Sets the actor's normalization buffers (in place) from demonstration data.

    * actions (``[..., action_dim]``, any leading dims, e.g. ``[N, H, A]``): per-dim min/max,
      ``loc = (max + min) / 2``, ``scale = max((max - min) / 2, min_scale)``, so demos span
      ``[-1, 1]`` (a constant dim maps to ``0``).
    * observations (``[..., *obs_shape]``): per-feature mean / std over the leading dims;
      features with ``std < min_scale`` keep ``scale = 1`` (only centred), so a feature that was
      constant in the demos is not amplified ``1 / min_scale``-fold at deployment.

    Buffers are updated in place (``copy_``), so an ``ActionScaling(loc=actor.action_loc,
    scale=actor.action_scale)`` built before the fit (it shares the tensors) stays in sync, as
    long as neither is moved to another device.

    Args:
        actor (FlowMatchingActor): the actor to update.
        observations (torch.Tensor or None): demo observations; ``None`` keeps the current ones.
        actions (torch.Tensor or None): demo actions in env units; ``None`` keeps the current ones.

    Keyword Args:
        min_scale (float, optional): the floor on scales. Defaults to ``1e-3``.

    Returns:
        ``actor``.

    Examples:
        >>> actor = make_flow_actor(2, 1, 4, hidden=16, depth=1)
        >>> _ = fit_normalization(actor, torch.randn(100, 2), torch.rand(100, 4, 1) * 4 - 1)
        >>> bool(actor.normalize_action(torch.tensor([[3.0]])).le(1.0 + 1e-2).all())
        True
    """
    if actions is not None:
        flat = actions.reshape(-1, actor.action_dim).to(actor.action_loc)
        if not torch.isfinite(flat).all():
            raise ValueError("fit_normalization: actions contain NaN or inf values.")
        low, high = flat.min(0).values, flat.max(0).values
        actor.action_loc.copy_((high + low) / 2)
        actor.action_scale.copy_(((high - low) / 2).clamp_min(min_scale))
    if observations is not None:
        flat = observations.reshape(-1, *actor.obs_shape).to(actor.obs_loc)
        if not torch.isfinite(flat).all():
            raise ValueError("fit_normalization: observations contain NaN or inf values.")
        mean = flat.mean(0)
        std = flat.std(0, unbiased=False) if flat.shape[0] > 1 else torch.ones_like(mean)
        actor.obs_loc.copy_(mean)
        actor.obs_scale.copy_(torch.where(std < min_scale, torch.ones_like(std), std))
    return actor
