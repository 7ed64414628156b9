"""Success-rate evaluation of action-chunk policies on ManiSkill envs, with Wilson intervals.

:func:`evaluate_policy` runs a policy for exactly ``num_episodes`` episodes on a chunked ManiSkill
env built with ``ignore_terminations=True`` (as ManiSkill's own evaluation does: an episode runs to
the time limit whatever happens) and reports, per episode and aggregated:

- ``success_once``: the task was solved at some step of the episode;
- ``success_at_end``: the task is solved at the last step (the object is still in place);

each as a rate with its 95% Wilson score interval (:func:`wilson_interval`), plus a per-scene
breakdown (``scene_id`` / ``scene_seed`` → ``n``, successes, rates).

The policy writes a **normalized** chunk (``docs/design.md``); the env side maps it back to env
units with TorchRL's :class:`~torchrl.envs.transforms.ActionScaling` built from the actor's
``action_loc`` / ``action_scale`` (:func:`add_action_scaling`, :func:`make_policy_env`).

CLI (any checkpoint saved by the SFT recipe; env id, control mode, chunk size and horizon are
read from the checkpoint's ``extra``)::

    python -m torchrl_oes.evaluation --checkpoint PATH --episodes 200 --scenes fixed
    python -m torchrl_oes.evaluation --checkpoint PATH --episodes 200 --scenes random
    python -m torchrl_oes.evaluation --checkpoint PATH --scenes pool --num-scenes 50 --num-envs 4 --parallel
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import ActionScaling
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_oes.envs.scenes import SceneConfig

__all__ = [
    "EvalResult",
    "SceneResult",
    "add_action_scaling",
    "evaluate_policy",
    "make_policy_env",
    "paired_comparison",
    "record_episode_frames",
    "scene_config",
    "wilson_interval",
]


# --------------------------------------------------------------------------------------------- #
# statistics
# --------------------------------------------------------------------------------------------- #
def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``successes / n``.

    Args:
        successes (int): number of successes, ``0 <= successes <= n``.
        n (int): number of trials. ``n = 0`` gives the uninformative ``(0.0, 1.0)``.
        z (float, optional): the normal quantile; ``1.96`` (default) for a 95% interval.

    Returns:
        ``(low, high)``, clipped to ``[0, 1]``.

    Examples:
        >>> tuple(round(x, 3) for x in wilson_interval(8, 10))
        (0.49, 0.943)
        >>> wilson_interval(0, 10)[0], round(wilson_interval(0, 10)[1], 3)
        (0.0, 0.278)
    """
    successes, n = int(successes), int(n)
    if n < 0 or not 0 <= successes <= max(n, 0):
        raise ValueError(f"wilson_interval needs 0 <= successes <= n, got {successes}/{n}.")
    if z <= 0:
        raise ValueError(f"z must be positive, got {z}.")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = (z / denom) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    low, high = max(0.0, center - half), min(1.0, center + half)
    # exact at the boundaries (rounding would otherwise leave 1e-17 instead of 0)
    if successes == 0:
        low = 0.0
    if successes == n:
        high = 1.0
    return low, high


def paired_comparison(a: dict, b: dict, key: str = "success_once") -> dict:
    """Two evaluations of the same episodes (same env config, seed and count): a paired test.

    ``a`` / ``b`` are :meth:`EvalResult.to_dict` outputs with their ``episodes`` (the CLI's
    ``--json``). With the same env config and seed the two policies meet the same scene and
    initial state in each episode (checked through the scene sequence; the latent draws part
    once episode lengths differ), so the exact McNemar test on the discordant episodes resolves
    differences that two separate Wilson intervals can't.

    Returns:
        ``{"n", "rate_a", "rate_b", "only_a", "only_b", "p_value", "scenes_up", "scenes_down",
        "scenes_equal"}``: ``only_a`` episodes succeed under ``a`` alone; ``p_value`` is the
        two-sided exact binomial test of ``only_a`` vs ``only_b``; the scene counts compare the
        per-scene rates (:func:`per_scene_comparison`).
    """
    from scipy.stats import binomtest

    eps = []
    for name, res in (("a", a), ("b", b)):
        episodes = res.get("episodes")
        if not episodes:
            raise ValueError(f"paired_comparison: evaluation {name} has no per-episode records "
                             "(save it with episodes, e.g. the CLI's --json).")
        eps.append(sorted(episodes, key=lambda e: e["index"]))
    ea, eb = eps
    devices = [res.get("sim_device", "cpu") for res in (a, b)]  # written before 2026-12-24: the CPU sim
    if devices[0] != devices[1]:
        raise ValueError(f"paired_comparison: evaluation a ran on the {devices[0]} sim, b on the "
                         f"{devices[1]} sim; a scene seed places another scene on ManiSkill's GPU sim "
                         "than on its CPU sim, so their episodes do not pair.")
    if len(ea) != len(eb) or any(x["scene_seed"] != y["scene_seed"] for x, y in zip(ea, eb)):
        raise ValueError("paired_comparison: the two evaluations did not run the same episodes "
                         "(episode counts or scene sequences differ): use the same env config, "
                         "seed and number of episodes.")
    only_a = sum(bool(x[key]) and not y[key] for x, y in zip(ea, eb))
    only_b = sum(bool(y[key]) and not x[key] for x, y in zip(ea, eb))
    p = binomtest(only_a, only_a + only_b, 0.5).pvalue if only_a + only_b else 1.0
    scenes = per_scene_comparison({"a": a, "b": b}, key=key)
    up = sum(r["a_rate"] > r["b_rate"] for r in scenes)
    down = sum(r["a_rate"] < r["b_rate"] for r in scenes)
    return {
        "n": len(ea),
        "rate_a": sum(bool(x[key]) for x in ea) / len(ea),
        "rate_b": sum(bool(y[key]) for y in eb) / len(eb),
        "only_a": only_a, "only_b": only_b, "p_value": float(p),
        "scenes_up": up, "scenes_down": down, "scenes_equal": len(scenes) - up - down,
    }


# --------------------------------------------------------------------------------------------- #
# results
# --------------------------------------------------------------------------------------------- #
@dataclass
class SceneResult:
    """Outcomes on one scene (``scene_id`` / ``scene_seed``; ``scene_id = -1`` for random scenes)."""

    scene_id: int
    scene_seed: int
    n: int
    success_once: int
    success_at_end: int

    @property
    def rate_once(self) -> float:
        return self.success_once / self.n if self.n else float("nan")

    @property
    def rate_at_end(self) -> float:
        return self.success_at_end / self.n if self.n else float("nan")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["rate_once"] = self.rate_once
        d["rate_at_end"] = self.rate_at_end
        return d


@dataclass
class EvalResult:
    """The outcome of :func:`evaluate_policy`.

    Attributes:
        num_episodes: episodes counted (exactly the ``num_episodes`` asked for).
        num_success_once / num_success_at_end: successful episodes under each criterion.
        success_once / success_at_end: the rates.
        success_once_ci / success_at_end_ci: 95% Wilson intervals ``(low, high)``.
        per_scene: one :class:`SceneResult` per distinct ``(scene_id, scene_seed)``, sorted.
        episodes: per-episode records (``index``, ``env_row``, ``scene_id``, ``scene_seed``,
            ``success_once``, ``success_at_end``, ``num_chunks``, ``return``), in the order
            episodes were assigned (row order at each reset).
        seed, exploration_type, num_envs, wall_time_s, num_chunk_steps (policy calls × envs,
            surplus rows included), label: run information.
        sim_device: the device the env stepped on, ``"cpu"`` or ``"cuda"`` (ManiSkill's GPU sim:
            its tasks draw placements with the CUDA generator, so a scene seed there is another
            scene than on the CPU sim; :func:`paired_comparison` refuses to pair the two).
    """

    num_episodes: int
    num_success_once: int
    num_success_at_end: int
    success_once: float
    success_at_end: float
    success_once_ci: tuple[float, float]
    success_at_end_ci: tuple[float, float]
    per_scene: list[SceneResult] = field(default_factory=list)
    episodes: list[dict] = field(default_factory=list)
    seed: int | None = None
    exploration_type: str = "random"
    num_envs: int = 1
    wall_time_s: float = float("nan")
    num_chunk_steps: int = 0
    label: str = ""
    sim_device: str = "cpu"

    @classmethod
    def from_episodes(cls, episodes: Sequence[Mapping], **info: Any) -> EvalResult:
        """Aggregates per-episode records (dicts with the keys listed in :attr:`episodes`)."""
        episodes = [dict(e) for e in episodes]
        n = len(episodes)
        once = sum(bool(e["success_once"]) for e in episodes)
        end = sum(bool(e["success_at_end"]) for e in episodes)
        scenes: dict[tuple[int, int], list[int]] = {}
        for e in episodes:
            s = scenes.setdefault((int(e["scene_id"]), int(e["scene_seed"])), [0, 0, 0])
            s[0] += 1
            s[1] += bool(e["success_once"])
            s[2] += bool(e["success_at_end"])
        per_scene = [
            SceneResult(sid, sseed, c[0], c[1], c[2]) for (sid, sseed), c in sorted(scenes.items())
        ]
        return cls(
            num_episodes=n,
            num_success_once=once,
            num_success_at_end=end,
            success_once=once / n if n else float("nan"),
            success_at_end=end / n if n else float("nan"),
            success_once_ci=wilson_interval(once, n),
            success_at_end_ci=wilson_interval(end, n),
            per_scene=per_scene,
            episodes=episodes,
            **info,
        )

    def to_dict(self, *, episodes: bool = True) -> dict:
        """Plain (json-able) data; ``episodes=False`` drops the per-episode records."""
        d = {
            "num_episodes": self.num_episodes,
            "num_success_once": self.num_success_once,
            "num_success_at_end": self.num_success_at_end,
            "success_once": self.success_once,
            "success_at_end": self.success_at_end,
            "success_once_ci": list(self.success_once_ci),
            "success_at_end_ci": list(self.success_at_end_ci),
            "per_scene": [s.to_dict() for s in self.per_scene],
            "seed": self.seed,
            "exploration_type": self.exploration_type,
            "num_envs": self.num_envs,
            "wall_time_s": self.wall_time_s,
            "num_chunk_steps": self.num_chunk_steps,
            "label": self.label,
            "sim_device": self.sim_device,
        }
        if episodes:
            d["episodes"] = [dict(e) for e in self.episodes]
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> EvalResult:
        """Inverse of :meth:`to_dict` (recomputed from the episodes when they are present)."""
        info = {k: d[k] for k in ("seed", "exploration_type", "num_envs", "wall_time_s",
                                  "num_chunk_steps", "label", "sim_device") if k in d}
        if d.get("episodes"):
            return cls.from_episodes(d["episodes"], **info)
        return cls(
            num_episodes=int(d["num_episodes"]),
            num_success_once=int(d["num_success_once"]),
            num_success_at_end=int(d["num_success_at_end"]),
            success_once=float(d["success_once"]),
            success_at_end=float(d["success_at_end"]),
            success_once_ci=tuple(d["success_once_ci"]),
            success_at_end_ci=tuple(d["success_at_end_ci"]),
            per_scene=[
                SceneResult(**{k: s[k] for k in ("scene_id", "scene_seed", "n", "success_once",
                                                 "success_at_end")})
                for s in d.get("per_scene", [])
            ],
            **info,
        )

    def metrics(self, prefix: str = "eval/") -> dict[str, float]:
        """Scalar metrics for a logger: ``{prefix}success_once``, ``..._low``, ``..._high``, ..."""
        return {
            f"{prefix}success_once": self.success_once,
            f"{prefix}success_once_low": self.success_once_ci[0],
            f"{prefix}success_once_high": self.success_once_ci[1],
            f"{prefix}success_at_end": self.success_at_end,
            f"{prefix}success_at_end_low": self.success_at_end_ci[0],
            f"{prefix}success_at_end_high": self.success_at_end_ci[1],
            f"{prefix}num_episodes": float(self.num_episodes),
        }

    def table(self, *, max_scenes: int = 20) -> str:
        """A printable summary; per-scene rows (at most ``max_scenes``) when scenes repeat."""
        head = f"evaluation{f' [{self.label}]' if self.label else ''}: {self.num_episodes} episodes"
        head += f", {self.exploration_type}, seed={self.seed}, {self.num_envs} env(s)"
        if math.isfinite(self.wall_time_s):
            head += f", {self.wall_time_s:.1f}s"
        lines = [
            head,
            f"  {'criterion':<15}{'successes':>10}{'rate':>8}   95% Wilson CI",
            f"  {'success_once':<15}{self.num_success_once:>10}{self.success_once:>8.3f}"
            f"   [{self.success_once_ci[0]:.3f}, {self.success_once_ci[1]:.3f}]",
            f"  {'success_at_end':<15}{self.num_success_at_end:>10}{self.success_at_end:>8.3f}"
            f"   [{self.success_at_end_ci[0]:.3f}, {self.success_at_end_ci[1]:.3f}]",
        ]
        repeated = [s for s in self.per_scene if s.n > 1]
        if repeated:
            lines.append(f"  per scene ({len(self.per_scene)} scenes):")
            lines.append(f"    {'scene_id':>8}{'seed':>12}{'n':>6}{'once':>7}{'at_end':>8}")
            for s in self.per_scene[:max_scenes]:
                lines.append(
                    f"    {s.scene_id:>8}{s.scene_seed:>12}{s.n:>6}{s.rate_once:>7.2f}"
                    f"{s.rate_at_end:>8.2f}"
                )
            if len(self.per_scene) > max_scenes:
                lines.append(f"    ... {len(self.per_scene) - max_scenes} more")
        else:
            lines.append(f"  {len(self.per_scene)} distinct scenes (one episode each)")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.table()


# --------------------------------------------------------------------------------------------- #
# env side: normalized chunk -> env units
# --------------------------------------------------------------------------------------------- #
def _action_stats(actor: Any) -> tuple[torch.Tensor, torch.Tensor]:
    loc = getattr(actor, "action_loc", None)
    scale = getattr(actor, "action_scale", None)
    if not isinstance(loc, torch.Tensor) or not isinstance(scale, torch.Tensor):
        raise TypeError(
            f"{type(actor).__name__} has no `action_loc` / `action_scale` tensors: the env-side "
            "ActionScaling needs the actor's action normalization (see FlowMatchingActor)."
        )
    return loc, scale


def add_action_scaling(env: EnvBase, actor: Any) -> TransformedEnv:
    """Appends ``ActionScaling(loc=actor.action_loc, scale=actor.action_scale)`` to ``env``.

    The policy's chunk (normalized, ``a_norm = (a_env - loc) / scale``) then goes through
    ``ActionScaling``'s inverse path, ``a_env = a_norm * scale + loc``, before the chunk is
    executed. The transform holds the actor's buffers themselves (no copy), so a later
    :func:`~torchrl_oes.modules.fit_normalization` on the actor is seen by the env.

    Args:
        env: a chunked env (action ``[*B, H, action_dim]``), e.g. from
            :func:`~torchrl_oes.envs.make_maniskill_env` with ``chunk_size=H``. A
            :class:`~torchrl.envs.TransformedEnv` gets the transform appended in place; any other
            env is wrapped.
        actor: anything with ``action_loc`` / ``action_scale`` tensors of shape ``[action_dim]``
            (and, if it has one, a ``chunk_size`` matching the env's chunk length).

    Returns:
        the env with the transform (outermost).
    """
    loc, scale = _action_stats(actor)
    action_shape = env.action_spec.shape
    if action_shape[-1] != loc.shape[-1]:
        raise ValueError(
            f"the actor's action normalization has size {loc.shape[-1]}, but the env's action "
            f"has size {action_shape[-1]} (action spec shape {tuple(action_shape)})."
        )
    chunk = getattr(actor, "chunk_size", None)
    if chunk is not None and (len(action_shape) < 2 or action_shape[-2] != chunk):
        raise ValueError(
            f"the actor emits chunks of {chunk} actions, but the env's action spec has shape "
            f"{tuple(action_shape)}; build the env with chunk_size={chunk}."
        )
    scaling = ActionScaling(loc=loc, scale=scale)
    if isinstance(env, TransformedEnv):
        env.append_transform(scaling)
        return env
    return TransformedEnv(env, scaling)


def scene_config(
    scenes: str | int | Mapping | SceneConfig | None,
    *,
    scene_seed: int | None = None,
    num_scenes: int = 50,
    order: Literal["cycle", "random"] = "cycle",
) -> SceneConfig:
    """A :class:`SceneConfig` from a name (``"fixed"``, ``"pool"``, ``"random"``) and options.

    ``scene_seed`` is the fixed scene's seed (``"fixed"``, default 0) or the pool's first seed
    (``"pool"``, default 0). Other inputs (an int seed, a dict, a ``SceneConfig``) go through
    :meth:`SceneConfig.from_any` unchanged.
    """
    if isinstance(scenes, str):
        seed = 0 if scene_seed is None else int(scene_seed)
        if scenes == "fixed":
            return SceneConfig(mode="fixed", seed=seed)
        if scenes == "pool":
            return SceneConfig(mode="pool", seed=seed, num_scenes=num_scenes, order=order)
        if scenes == "random":
            return SceneConfig(mode="random")
        raise ValueError(f"scenes must be 'fixed', 'pool' or 'random', got {scenes!r}.")
    return SceneConfig.from_any(scenes)


def make_policy_env(
    actor: Any,
    env_id: str,
    *,
    num_envs: int = 1,
    scenes: str | int | Mapping | SceneConfig | None = "random",
    control_mode: str | None = "pd_ee_delta_pos",
    max_episode_steps: int | None = None,
    ignore_terminations: bool = True,
    chunk_size: int | None = None,
    sim_backend: str = "cpu",
    parallel: bool = True,
    clip_actions: tuple[float, float] | None = None,
    **kwargs: Any,
) -> TransformedEnv:
    """A chunked ManiSkill env that executes ``actor``'s normalized chunks.

    ``make_maniskill_env(env_id, chunk_size=H, ignore_terminations=..., scenes=...)`` followed by
    :func:`add_action_scaling`. ``H`` defaults to ``actor.chunk_size``. With ``clip_actions=(low,
    high)`` the normalized chunk is clipped to ``[low, high]`` before it is scaled (TorchRL's
    ``ClipTransform`` on the action), as the Online-ES rollout env's
    :class:`~torchrl_oes.transforms.TrajectoryPerturbation` does (``(-1, 1)``: the demos' range
    with min-max normalization); without it only the simulator's own action bounds apply.

    Keyword Args:
        num_envs: envs in the batch (CPU sim: ``num_envs`` worker processes with
            ``parallel=True``, else a :class:`~torchrl.envs.SerialEnv`).
        scenes: see :func:`scene_config` / :class:`~torchrl_oes.envs.SceneConfig`.
        control_mode, max_episode_steps, sim_backend: see
            :class:`~torchrl_oes.envs.ManiSkillEnv`.
        ignore_terminations: run every episode to the time limit and report ``success_once`` /
            ``success_at_end`` (default ``True``, what :func:`evaluate_policy` expects).
        **kwargs: forwarded to :func:`~torchrl_oes.envs.make_maniskill_env`.
    """
    from torchrl_oes.envs import make_maniskill_env
    from torchrl_oes.envs.maniskill import _device_key, _sim_device

    if clip_actions is not None:
        low, high = (float(v) for v in clip_actions)
        if not low < high:
            raise ValueError(f"clip_actions=(low, high) needs low < high, got {clip_actions!r}.")
    # the policy computes on the sim's data (cuda for the GPU sim): checked before any env is built
    if isinstance(actor, torch.nn.Module):
        devices = {p.device for p in actor.parameters()} | {b.device for b in actor.buffers()}
        sim_device = _sim_device(sim_backend)
        if devices and {_device_key(d) for d in devices} != {_device_key(sim_device)}:
            raise ValueError(
                f"the policy is on {', '.join(sorted(map(str, devices)))} but sim_backend={sim_backend!r} "
                f"steps on {sim_device}: move it first (policy.to({str(sim_device)!r}))."
            )
    if chunk_size is None:
        chunk_size = getattr(actor, "chunk_size", None)
        if chunk_size is None:
            raise ValueError("chunk_size is required for an actor without a `chunk_size`.")
    env = make_maniskill_env(
        env_id,
        num_envs=num_envs,
        sim_backend=sim_backend,
        chunk_size=int(chunk_size),
        parallel=parallel,
        scenes=scene_config(scenes),
        control_mode=control_mode,
        max_episode_steps=max_episode_steps,
        ignore_terminations=ignore_terminations,
        **kwargs,
    )
    try:
        env = add_action_scaling(env, actor)
        if clip_actions is not None:
            from torchrl.envs.transforms import ClipTransform

            # outermost: its inverse runs first, on the policy's normalized chunk
            env.append_transform(ClipTransform(in_keys_inv=["action"], low=low, high=high))
    except BaseException:
        env.close()  # e.g. an action size that does not match the actor: no workers left behind
        raise
    return env


# --------------------------------------------------------------------------------------------- #
# the evaluation loop
# --------------------------------------------------------------------------------------------- #
_EXPLORATION = {
    "random": ExplorationType.RANDOM,
    "deterministic": ExplorationType.DETERMINISTIC,
    "mode": ExplorationType.MODE,
    "mean": ExplorationType.MEAN,
}


def _exploration(value: ExplorationType | str) -> ExplorationType:
    if isinstance(value, ExplorationType):
        return value
    key = str(value).lower()
    if key not in _EXPLORATION:
        raise ValueError(
            f"exploration_type must be one of {sorted(_EXPLORATION)} or an ExplorationType, "
            f"got {value!r}."
        )
    return _EXPLORATION[key]


def _flat(td: TensorDictBase, key: NestedKey, n: int, default: Any = None) -> torch.Tensor | None:
    value = td.get(key, default=None)
    if value is None:
        return default
    return value.reshape(n, -1)[:, 0].cpu() if value.numel() >= n else value.reshape(-1).cpu()


def evaluate_policy(
    policy: TensorDictModuleBase | Callable[[TensorDictBase], TensorDictBase],
    env_or_factory: EnvBase | Callable[..., EnvBase] | str,
    *,
    num_episodes: int,
    scenes: str | int | Mapping | SceneConfig | None = None,
    seed: int | None = 0,
    exploration_type: ExplorationType | str = ExplorationType.RANDOM,
    num_envs: int = 1,
    progress: bool = True,
    label: str = "",
    success_once_key: NestedKey = "success_once",
    success_at_end_key: NestedKey = "success_at_end",
    success_key: NestedKey = "success",
    max_chunk_steps: int | None = None,
    max_episode_chunks: int = 10_000,
    **env_kwargs: Any,
) -> EvalResult:
    """Runs ``policy`` for exactly ``num_episodes`` episodes and reports its success rates.

    Episodes run until the env reports ``done`` — with ``ignore_terminations=True`` (the default
    of the envs this function builds) that is the time limit, so a success does not end the
    episode and both ``success_once`` and ``success_at_end`` are meaningful.

    A batch of ``N`` envs (``SerialEnv`` / ``ParallelEnv`` from ``make_maniskill_env``) is run in
    lock step with TorchRL's ``step_and_maybe_reset`` (done rows are reset, the others continue).
    Each episode gets an index when it starts (row order at every reset); episodes ``0 ..
    num_episodes - 1`` are recorded when they finish, each exactly once, and the loop stops when
    all of them have finished. Episodes started beyond that (rows that keep running in the last
    round) are discarded whatever their outcome, so the selection does not depend on outcomes.

    Seeding: the env is seeded with ``env.set_seed(seed)`` (scene draws, pool order) and the
    policy's sampling runs under ``torch.random.fork_rng`` seeded with ``seed`` (the caller's RNG
    state is left untouched). The same seed, env configuration and ``N`` give the same result.

    Args:
        policy: a TensorDictModule writing the **normalized** chunk ``"action"``
            ``[N, H, action_dim]`` (e.g. :class:`~torchrl_oes.modules.FlowMatchingActor`).
        env_or_factory: an env (used as is and left open: it must already map normalized chunks
            to env units, e.g. built by :func:`make_policy_env`; ``scenes`` must then be
            ``None``), a factory called as ``factory(**env_kwargs)`` (plus ``scenes=`` when given)
            and closed afterwards, or a ManiSkill env id, built with
            ``make_policy_env(policy, env_id, scenes=scenes, num_envs=num_envs, **env_kwargs)``
            (``scenes`` defaults to ``"random"``) and closed afterwards.

    Keyword Args:
        num_episodes: episodes to count (>= 1).
        scenes: scene setting for a built env (see :func:`scene_config`).
        seed: seeds env and policy sampling; ``None`` leaves both unseeded (the latents then
            come from, and advance, the caller's RNG: two unseeded calls differ).
        exploration_type: ``RANDOM`` (default: the flow policy samples its latent ``z``) or
            ``DETERMINISTIC`` (``z = 0``); an :class:`ExplorationType` or its name.
        num_envs: batch size when the env is built from an env id.
        progress: show a tqdm progress bar.
        label: a name stored in the result (e.g. ``"fixed"``).
        success_once_key / success_at_end_key: the env's entries (ManiSkill envs with
            ``ignore_terminations=True``). When the env lacks them they are computed from
            ``success_key`` at chunk boundaries (any / last), which can miss a success reached
            and lost inside a chunk.
        max_chunk_steps: a limit on policy calls in all (default: none). An env without a time
            limit raises anyway: no episode may run past ``max_episode_chunks``.
        max_episode_chunks: the longest episode, in chunks, before it is taken for an env without
            a time limit (default ``10_000``).
        **env_kwargs: options for :func:`make_policy_env` or the factory.

    Returns:
        :class:`EvalResult`.

    Examples:
        >>> from torchrl_oes.modules import make_flow_actor
        >>> actor = make_flow_actor(35, 4, 8, hidden=32, depth=1)
        >>> res = evaluate_policy(actor, "PushCube-v1", num_episodes=2, scenes="fixed",
        ...                       max_episode_steps=16, progress=False)
        >>> res.num_episodes
        2
    """
    if isinstance(num_episodes, bool) or int(num_episodes) != num_episodes or num_episodes < 1:
        raise ValueError(f"num_episodes must be a positive integer, got {num_episodes!r}.")
    num_episodes = int(num_episodes)
    etype = _exploration(exploration_type)
    own_env = not isinstance(env_or_factory, EnvBase)
    if isinstance(env_or_factory, EnvBase):
        if scenes is not None or env_kwargs:
            raise ValueError(
                "evaluate_policy got an env instance together with scenes/env options; configure "
                "the env when building it (make_policy_env(..., scenes=...)) or pass a factory."
            )
        env = env_or_factory
    elif isinstance(env_or_factory, str):
        env = make_policy_env(
            policy, env_or_factory, num_envs=num_envs,
            scenes="random" if scenes is None else scenes, **env_kwargs,
        )
    elif callable(env_or_factory):
        kwargs = dict(env_kwargs)
        if scenes is not None:
            kwargs["scenes"] = scenes
        env = env_or_factory(**kwargs)
        if not isinstance(env, EnvBase):
            raise TypeError(f"the env factory returned {type(env).__name__}, not a TorchRL env.")
    else:
        raise TypeError(
            "env_or_factory must be a TorchRL env, a callable returning one, or an env id, got "
            f"{type(env_or_factory).__name__}."
        )
    max_chunk_steps = None if max_chunk_steps is None else int(max_chunk_steps)

    start = time.perf_counter()
    try:
        with _seeded_rollouts(policy, env, seed, etype):
            episodes, chunk_steps = _run(
                policy, env, num_episodes, progress=progress, label=label,
                keys=(success_once_key, success_at_end_key, success_key),
                max_chunk_steps=max_chunk_steps, max_episode_chunks=int(max_episode_chunks),
            )
    finally:
        if own_env:
            env.close()
    n_rows = int(env.batch_size.numel()) if len(env.batch_size) else 1
    return EvalResult.from_episodes(
        episodes,
        seed=seed,
        exploration_type=str(etype.name).lower() if hasattr(etype, "name") else str(etype),
        num_envs=n_rows,
        wall_time_s=time.perf_counter() - start,
        num_chunk_steps=chunk_steps,
        label=label,
        sim_device=_sim_device_type(env),
    )


def _sim_device_type(env: EnvBase) -> str:
    """The device the simulator steps on: the innermost env's (a ``DeviceCastTransform``, or a
    ``ParallelEnv(device="cuda")`` over CPU-sim workers, only moves its outputs)."""
    from torchrl.envs.batched_envs import BatchedEnvBase

    inner = env
    while isinstance(inner, TransformedEnv):
        inner = inner.base_env
    if isinstance(inner, BatchedEnvBase):
        meta = inner.meta_data
        device = (meta[0] if isinstance(meta, list) else meta).device
    else:
        device = inner.device
    return "cpu" if device is None else torch.device(device).type


@contextlib.contextmanager
def _seeded_rollouts(policy, env: EnvBase, seed: int | None, etype: ExplorationType):
    """The context every evaluation rollout runs in: the policy in eval mode (its mode restored
    after), no grad, ``etype``, and, with a ``seed``, the env and the policy's latent draws seeded
    under a fork of the caller's RNG (the policy's CUDA devices too), left as it was afterwards."""
    was_training = getattr(policy, "training", None)
    rng_devices = []  # the policy's latent draws use its device's RNG: fork (and restore) that one too
    if isinstance(policy, torch.nn.Module):
        policy.eval()
        rng_devices = sorted({p.device.index or 0 for p in policy.parameters() if p.device.type == "cuda"})
    try:
        # unseeded, the draws come from (and advance) the caller's RNG: a fork would restore it,
        # and two unseeded evaluations in a row would replay the same latents
        forked = torch.random.fork_rng(devices=rng_devices) if seed is not None else contextlib.nullcontext()
        with forked, torch.no_grad(), set_exploration_type(etype):
            if seed is not None:
                torch.manual_seed(int(seed))
                env.set_seed(int(seed))
            yield
    finally:
        if isinstance(policy, torch.nn.Module) and was_training:
            policy.train()


def _run(
    policy, env: EnvBase, num_episodes: int, *, progress: bool, label: str, keys, max_chunk_steps,
    max_episode_chunks: int = 10_000,
) -> tuple[list[dict], int]:
    from tqdm.auto import tqdm

    once_key, end_key, success_key = keys
    n = int(env.batch_size.numel()) if len(env.batch_size) else 1
    records: dict[int, dict] = {}
    row_episode = torch.arange(n)  # the episode index each row is running
    next_index = n
    num_chunks = torch.zeros(n, dtype=torch.long)
    returns = torch.zeros(n, dtype=torch.float64)
    seen_success = torch.zeros(n, dtype=torch.bool)  # fallback when the env has no success_once
    steps = 0
    desc = f"eval{f' [{label}]' if label else ''}"
    bar = tqdm(total=num_episodes, desc=desc, unit="ep", disable=not progress, leave=False)
    try:
        td = env.reset()
        while len(records) < num_episodes:
            if max_chunk_steps is not None and steps >= max_chunk_steps:
                raise RuntimeError(
                    f"evaluate_policy: {len(records)}/{num_episodes} episodes finished after "
                    f"{steps} policy calls (max_chunk_steps={max_chunk_steps})."
                )
            if int(num_chunks.max()) >= max_episode_chunks:
                raise RuntimeError(
                    f"evaluate_policy: an episode has run {int(num_chunks.max())} chunks without "
                    f"ending ({len(records)}/{num_episodes} episodes finished); does the env have a "
                    "time limit (max_episode_steps)? (max_episode_chunks sets this limit)"
                )
            td = policy(td)
            td, root = env.step_and_maybe_reset(td)
            steps += 1
            nxt = td.get("next")
            done = _flat(nxt, "done", n).to(torch.bool)
            success = _flat(nxt, success_key, n, torch.zeros(n)).to(torch.bool)
            once = _flat(nxt, once_key, n)
            at_end = _flat(nxt, end_key, n)
            reward = _flat(nxt, "reward", n, torch.zeros(n))
            seen_success |= success
            num_chunks += 1
            returns += reward.to(torch.float64)
            if done.any():
                scene_id = _flat(nxt, "scene_id", n, torch.full((n,), -1))
                scene_seed = _flat(nxt, "scene_seed", n, torch.full((n,), -1))
                for row in done.nonzero().view(-1).tolist():
                    index = int(row_episode[row])
                    if index < num_episodes:
                        records[index] = {
                            "index": index,
                            "env_row": row,
                            "scene_id": int(scene_id[row]),
                            "scene_seed": int(scene_seed[row]),
                            "success_once": bool(once[row] if once is not None else seen_success[row]),
                            "success_at_end": bool(at_end[row] if at_end is not None else success[row]),
                            "num_chunks": int(num_chunks[row]),
                            "return": float(returns[row]),
                        }
                        bar.update(1)
                    row_episode[row] = next_index
                    next_index += 1
                    num_chunks[row] = 0
                    returns[row] = 0.0
                    seen_success[row] = False
                if records:
                    rate = sum(r["success_once"] for r in records.values()) / len(records)
                    bar.set_postfix(success_once=f"{rate:.2f}", refresh=False)
            td = root
    finally:
        bar.close()
    return [records[i] for i in range(num_episodes)], steps * n


# --------------------------------------------------------------------------------------------- #
# pictures of an episode
# --------------------------------------------------------------------------------------------- #
def record_episode_frames(
    policy: Any,
    env_id: str,
    path: str | Path | None = None,
    *,
    scenes: str | int | Mapping | SceneConfig | None = "random",
    seed: int = 0,
    num_frames: int = 8,
    exploration_type: ExplorationType | str = ExplorationType.RANDOM,
    camera: str | None = None,
    title: str = "",
    max_chunk_steps: int = 1000,
    **env_kwargs: Any,
) -> dict:
    """Runs one episode with a camera and saves ``num_frames`` of its frames side by side as a PNG.

    The episode is :func:`evaluate_policy`'s first one with the same ``seed``, scenes, exploration
    type, env options and a single env (``num_envs=1``): the env is built by
    :func:`make_policy_env` with ``from_pixels=True`` (the policy still reads the flat state), and
    seeded, and the policy's latents drawn, the same way. Each frame is the camera image at the end
    of a chunk (the first: after the reset), marked where the task reports success.

    Returns ``{"frames": uint8 [T + 1, H, W, 3], "success": [T + 1] bools, "actions": the T
    normalized chunks, "success_once", "success_at_end", "shown": the frame indices in the
    picture, "path"}``.
    """
    if isinstance(num_frames, bool) or int(num_frames) != num_frames or num_frames < 1:
        raise ValueError(f"num_frames must be a positive integer, got {num_frames!r}.")
    env = make_policy_env(policy, env_id, num_envs=1, scenes=scenes, parallel=False, from_pixels=True,
                          camera=camera, **env_kwargs)
    frames, success, actions = [], [], []
    try:
        with _seeded_rollouts(policy, env, int(seed), _exploration(exploration_type)):  # as evaluate_policy
            td = env.reset()
            frames.append(td["pixels"].reshape(td["pixels"].shape[-3:]).clone())
            success.append(bool(td["success"].any()))
            once = at_end = None
            for _ in range(int(max_chunk_steps)):
                td = policy(td)
                actions.append(td["action"].reshape(td["action"].shape[-2:]).clone())
                td, root = env.step_and_maybe_reset(td)
                nxt = td["next"]
                frames.append(nxt["pixels"].reshape(nxt["pixels"].shape[-3:]).clone())
                success.append(bool(nxt["success"].any()))
                if bool(nxt["done"].any()):
                    once = bool(nxt.get("success_once", torch.tensor(any(success))).any())
                    at_end = bool(nxt.get("success_at_end", nxt["success"]).any())
                    break
                td = root
            else:
                raise RuntimeError(f"record_episode_frames: no episode end after {max_chunk_steps} chunks.")
    finally:
        env.close()
    count = len(frames)
    k = min(int(num_frames), count)  # evenly spaced, first and last frame included
    shown = sorted({round(i * (count - 1) / max(k - 1, 1)) for i in range(k)})
    out = {"frames": torch.stack(frames), "success": success, "actions": actions, "success_once": once,
           "success_at_end": at_end, "shown": shown, "path": None}
    if path is not None:
        out["path"] = str(_plot_frames(out, Path(path), title or env_id))
    return out


def _plot_frames(record: dict, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = record["shown"]
    fig, axes = plt.subplots(1, len(shown), figsize=(2.0 * len(shown), 2.5), squeeze=False)
    for ax, i in zip(axes[0], shown):
        ax.imshow(record["frames"][i].cpu().numpy())
        ok = record["success"][i]
        ax.set_title("reset" if i == 0 else f"chunk {i}" + (" (success)" if ok else ""), fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
        for spine in ax.spines.values():
            spine.set_color("tab:green" if ok else "0.6")
            spine.set_linewidth(3 if ok else 1)
    fig.suptitle(f"{title}: success_once={record['success_once']}, success_at_end={record['success_at_end']}",
                 fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------- #
# CLI
# --------------------------------------------------------------------------------------------- #
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchrl_oes.evaluation",
        description="Evaluate a FlowMatchingActor checkpoint (saved by the SFT recipe) on its "
        "ManiSkill task: success_once / success_at_end with 95% Wilson intervals.",
    )
    p.add_argument("--checkpoint", required=True, help="path to an actor checkpoint (.pt)")
    p.add_argument("--episodes", type=int, default=200, help="episodes to evaluate (default 200)")
    p.add_argument("--scenes", choices=["fixed", "pool", "random"], default="random",
                   help="fixed scene, a pool of scenes, or fresh random scenes (default random)")
    p.add_argument("--scene-seed", type=int, default=None,
                   help="seed of the fixed scene / first seed of the pool (default: the "
                   "checkpoint's fixed scene, resp. the pool it was adapted on, else 0)")
    p.add_argument("--num-scenes", type=int, default=None,
                   help="pool size (--scenes pool; default: the pool it was trained on, else 50)")
    p.add_argument("--order", choices=["cycle", "random"], default=None,
                   help="pool order (default cycle: every scene as often)")
    p.add_argument("--num-envs", type=int, default=1, help="envs in the batch (CPU: processes)")
    p.add_argument("--parallel", action="store_true",
                   help="ParallelEnv workers for --num-envs > 1 (default: SerialEnv; on 2 shared "
                   "cores ParallelEnv was slower)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (scenes and latent z)")
    p.add_argument("--deterministic", action="store_true",
                   help="ExplorationType.DETERMINISTIC (z = 0) instead of RANDOM")
    p.add_argument("--env-id", default=None, help="override the checkpoint's env id")
    p.add_argument("--control-mode", default=None, help="override the checkpoint's control mode")
    p.add_argument("--sim-backend", default=None,
                   help="override the checkpoint's sim (e.g. cpu for a policy trained on the GPU sim, on a "
                        "machine without one)")
    p.add_argument("--max-episode-steps", type=int, default=None,
                   help="override the checkpoint's horizon")
    p.add_argument("--clip-actions", action=argparse.BooleanOptionalAction, default=True,
                   help="clip the normalized chunk to [-1, 1] (the demos' range) before it runs, as "
                        "the Online-ES rollout env executes it and the recipe evaluates it (default; "
                        "--no-clip-actions: only the simulator's action bounds, ~ +-4.6 normalized, "
                        "how the results in docs/experiments.md before 2026-12-16 were measured)")
    p.add_argument("--json", default=None, metavar="PATH", help="write the result as json")
    p.add_argument("--frames", default=None, metavar="PNG",
                   help="also save frames of the first episode (with one env: the evaluation's own) as a PNG")
    p.add_argument("--num-frames", type=int, default=8, help="frames in the --frames picture (default 8)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


_MAX_EVAL_SEED = 2**64 - 1  # torch.manual_seed's range for a non-negative seed (numpy's SeedSequence takes any)


def _load_cli_checkpoint(path: Path) -> Any:
    """``FlowMatchingActor.load_checkpoint(path)``; a ``ValueError`` naming ``path`` and why it is not one."""
    from torchrl_oes.modules import FlowMatchingActor
    from torchrl_oes.modules.flow_matching import _CHECKPOINT_FORMAT

    try:
        return FlowMatchingActor.load_checkpoint(path)
    except Exception as err:  # noqa: BLE001  (unreadable / foreign file: diagnosed below, one clear message)
        load_error = err
    not_one = (f"cannot load {path}: not a FlowMatchingActor checkpoint saved by "
               "FlowMatchingActor.save_checkpoint")
    try:  # why: read it as load_checkpoint does (weights_only: nothing in the file is executed)
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001
        text = str(err)
        if "Weights only load failed" in text:
            detail = next((ln.strip() for ln in text.splitlines() if "WeightsUnpickler error" in ln), "")
            reason = f"torch.load(weights_only=True) refuses an object it holds{': ' + detail if detail else ''}"
        else:
            reason = "torch.load cannot read it: not a file written by torch.save"
        raise ValueError(f"{not_one} ({reason}).") from load_error
    if not isinstance(ckpt, dict):
        reason = f"it holds a {type(ckpt).__name__}, not the dict save_checkpoint writes"
    elif "format" not in ckpt:
        keys = sorted(map(str, ckpt))
        shown = ", ".join(map(repr, keys[:8])) + (", ..." if len(keys) > 8 else "")
        reason = f"a dict without format={_CHECKPOINT_FORMAT!r}; its keys: {shown or 'none'}"
    elif ckpt["format"] != _CHECKPOINT_FORMAT:
        reason = f"its format is {ckpt['format']!r}, not {_CHECKPOINT_FORMAT!r}"
    elif missing := [k for k in ("config", "state_dict") if not isinstance(ckpt.get(k), dict)]:
        reason = f"no {' / '.join(map(repr, missing))} dict in it"
    else:  # one of ours that still does not load (a custom velocity net, an encoder, mismatched weights)
        raise ValueError(f"cannot load the FlowMatchingActor checkpoint {path}: {load_error}") from load_error
    raise ValueError(f"{not_one} ({reason}).") from load_error


def _check_cli_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Path:
    """The flag checks that need no checkpoint and no env: ``parser.error`` naming the flag."""
    from torchrl_oes.envs.scenes import _MAX_SEED

    path = Path(args.checkpoint).expanduser()
    if path.is_dir():
        parser.error(f"--checkpoint: {path} is a folder, not a checkpoint file")
    if not path.is_file():
        parser.error(f"--checkpoint: no such file: {path}")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.num_envs < 1:
        parser.error(f"--num-envs must be >= 1, got {args.num_envs}")
    if not 0 <= args.seed <= _MAX_EVAL_SEED:
        parser.error(f"--seed must be >= 0 and <= 2**64 - 1 (what torch.manual_seed takes), got {args.seed}")
    if args.scene_seed is not None and not 0 <= args.scene_seed <= _MAX_SEED:
        parser.error(f"--scene-seed must be >= 0 and <= 2**31 - 1 (a ManiSkill scene seed), got {args.scene_seed}")
    if args.num_frames < 1:
        parser.error(f"--num-frames must be >= 1, got {args.num_frames}")
    if args.num_scenes is not None and args.num_scenes < 1:
        parser.error(f"--num-scenes must be >= 1, got {args.num_scenes}")
    if args.max_episode_steps is not None and args.max_episode_steps < 1:
        parser.error(f"--max-episode-steps must be >= 1, got {args.max_episode_steps}")
    for flag, out in (("--json", args.json), ("--frames", args.frames)):
        if out and not Path(out).expanduser().resolve().parent.is_dir():
            parser.error(f"{flag}: the folder of {out} does not exist (checked before the evaluation runs)")
    return path


def _control_mode_error(err: AssertionError, control_mode: str | None, env_id: str, source: str) -> str:
    """ManiSkill's ``"<mode> not in supported modes: [...]"``, said with the flag (or file) it came from."""
    import re

    found = re.search(r"not in supported modes: (\[.*\])", str(err), flags=re.S)
    supported = found.group(1) if found else str(err)
    return f"{source}: {control_mode!r} is not a control mode of {env_id}'s robot; supported modes: {supported}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    path = _check_cli_args(parser, args)
    try:
        actor = _load_cli_checkpoint(path)
    except ValueError as err:
        parser.error(f"--checkpoint: {err}")
    extra = dict(getattr(actor, "checkpoint_extra", {}) or {})
    from torchrl_oes.envs.maniskill import _check_env_id, _sim_device

    sim_backend = args.sim_backend or extra.get("sim_backend", "cpu")
    try:  # the policy runs on the device of the sim it was trained on (cuda for the GPU sim)
        actor = actor.to(_sim_device(sim_backend))
    except (ValueError, RuntimeError) as err:  # e.g. a GPU-sim checkpoint without CUDA / PhysX GPU library
        parser.error(f"{'--sim-backend' if args.sim_backend else path}: {err}")
    if args.frames and extra.get("obs_mode", "state") != "state":
        parser.error(f"--frames records beside the flat state; {path} reads obs_mode={extra['obs_mode']!r}")
    env_id = args.env_id or extra.get("env_id")
    if env_id is None:
        parser.error(f"{path} has no env_id in its extra metadata: pass --env-id")
    try:  # before any env is built
        _check_env_id(env_id)
    except ValueError as err:
        parser.error(f"{'--env-id' if args.env_id else f'{path} (its env_id)'}: {err}")
    control_mode = args.control_mode or extra.get("control_mode")
    horizon = args.max_episode_steps or extra.get("max_episode_steps")
    chunk = extra.get("chunk_size", actor.chunk_size)
    if int(chunk) != actor.chunk_size:
        parser.error(f"{path}: extra chunk_size={chunk} but the actor's chunk_size is "
                     f"{actor.chunk_size}")
    scene_seed, num_scenes, order = args.scene_seed, args.num_scenes, args.order
    if scene_seed is None and args.scenes == "fixed":
        scene_seed = extra.get("eval_fixed_scene_seed", 0)
    # a checkpoint trained on a pool (Online-ES, PPO, GRPO) is evaluated on that pool by default
    trained_on = extra.get("train_scenes") or {}
    pool = trained_on if trained_on.get("mode") == "pool" and args.scenes == "pool" else {}
    if scene_seed is None and args.scenes == "pool":
        scene_seed = int(pool.get("seed", 0))
    order = "cycle" if order is None else order  # cycled: every scene as often (whatever the training order)
    if pool.get("seeds") and args.scene_seed is None and num_scenes is None:
        # the trained-on pool given as a seed list
        scenes = SceneConfig.from_any({**pool, "order": order})
    else:
        num_scenes = int(pool.get("num_scenes", 50)) if num_scenes is None else num_scenes
        try:
            scenes = scene_config(args.scenes, scene_seed=scene_seed, num_scenes=num_scenes, order=order)
        except ValueError as err:  # a pool running past the largest scene seed
            given = [f for f, v in (("--scene-seed", args.scene_seed), ("--num-scenes", args.num_scenes)) if v is not None]
            where = " / ".join(given) if given else f"the pool {path} was trained on"
            parser.error(f"scene seed {scene_seed} with {num_scenes} scenes (from {where}): {err}")
    torch.set_num_threads(1)
    try:
        result = evaluate_policy(
            actor,
            env_id,
            num_episodes=args.episodes,
            scenes=scenes,
            seed=args.seed,
            exploration_type="deterministic" if args.deterministic else "random",
            num_envs=args.num_envs,
            progress=not args.no_progress,
            label=args.scenes,
            control_mode=control_mode,
            max_episode_steps=horizon,
            obs_mode=extra.get("obs_mode", "state"),
            sim_backend=sim_backend,
            parallel=args.parallel,
            clip_actions=(-1.0, 1.0) if args.clip_actions else None,
        )
    except AssertionError as err:
        # ManiSkill asserts the control mode while it builds the env's robot (gym.make), before any step
        if "not in supported modes" not in str(err):
            raise
        parser.error(_control_mode_error(err, control_mode, env_id,
                                         "--control-mode" if args.control_mode else f"{path} (its control_mode)"))
    print(f"checkpoint: {path}\nenv: {env_id} ({control_mode}), chunk {actor.chunk_size}, "
          f"horizon {horizon}, scenes {scenes}, clip_actions {args.clip_actions}")
    print(result.table())
    if args.json:
        from torchrl_oes.provenance import provenance
        from torchrl_oes.sft import weights_fingerprint

        Path(args.json).write_text(json.dumps({
            **result.to_dict(), "clip_actions": args.clip_actions, "checkpoint": str(path),
            "checkpoint_fingerprint": weights_fingerprint(actor.state_dict()), "provenance": provenance(),
        }, indent=2))
        print(f"wrote {args.json}")
    if args.frames:
        record = record_episode_frames(
            actor, env_id, args.frames, scenes=scenes, seed=args.seed, num_frames=args.num_frames,
            exploration_type="deterministic" if args.deterministic else "random",
            control_mode=control_mode, max_episode_steps=horizon, sim_backend=sim_backend,
            clip_actions=(-1.0, 1.0) if args.clip_actions else None,
            title=f"{path.name}, {env_id}, first episode",
        )
        print(f"wrote {record['path']} ({len(record['shown'])} of {len(record['frames'])} frames)")
    return 0


def load_result_json(path) -> Any:
    """A result file written as JSON: ``path`` itself, gzipped when it ends in ``.gz``, or, when
    ``path`` does not exist, ``path + ".gz"`` (the results under ``docs/results`` larger than
    64 KB are stored gzipped, and the commands that made them name the plain ``.json``).

    Raises:
        FileNotFoundError: naming both paths tried.
    """
    import gzip

    path = Path(path)
    if not path.is_file() and path.suffix != ".gz" and path.with_name(path.name + ".gz").is_file():
        path = path.with_name(path.name + ".gz")
    if not path.is_file():
        tried = "" if path.suffix == ".gz" else f" (nor {path}.gz)"
        raise FileNotFoundError(f"no result file at {path}{tried}")
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        return json.load(f)


def check_eval_schedule(eval_cfg) -> None:
    """One clear error for a curve schedule that :func:`curve_point_due` cannot follow:
    ``eval.every`` must be an int >= 0 (0: no curve), ``eval.every_chunks`` null or an int >= 1.
    The Online-ES, PPO and GRPO recipes check their config with it before any work."""
    every = eval_cfg.get("every", 0)
    if isinstance(every, bool) or not isinstance(every, int) or every < 0:
        raise ValueError(f"eval.every must be an int >= 0 (0: no curve), got {every!r}.")
    every_chunks = eval_cfg.get("every_chunks", None)
    if every_chunks is not None and (isinstance(every_chunks, bool) or not isinstance(every_chunks, int)
                                     or every_chunks < 1):
        raise ValueError(f"eval.every_chunks must be null or an int >= 1, got {every_chunks!r}.")


def curve_scheduled(eval_cfg) -> bool:
    """Whether a training run has a curve at all: ``eval.every`` or ``eval.every_chunks`` (which
    overrides it) is set; its first point is the one at update 0."""
    return bool(eval_cfg.every or eval_cfg.get("every_chunks", None))


def curve_point_due(curve: list, *, update: int, chunks: int, eval_cfg) -> bool:
    """Whether a training run's curve gets a point now: each time ``chunks`` crossed another
    multiple of ``eval_cfg.every_chunks`` since the last point (when set; the comparison's schedule
    in env steps), else every ``eval_cfg.every`` updates (0: never)."""
    every_chunks = eval_cfg.get("every_chunks", None)
    if every_chunks:
        last = curve[-1]["chunks"] if curve else 0
        return chunks // int(every_chunks) > last // int(every_chunks)
    every = int(eval_cfg.every)
    return bool(every) and update % every == 0


def plot_success_curve(curve: list[dict], path, title: str, label: str, x: str = "update"):
    """Success (95% Wilson band) of the adapted policy and the SFT baseline against ``x``, as a PNG.

    ``curve`` holds points ``{x: ..., "adapted": EvalResult.to_dict(), "baseline": ...}``; a
    series with no points (e.g. ``eval.baseline=false``) is left out of the plot and its legend.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, color, lab in (("adapted", "tab:blue", label),
                             ("baseline", "tab:gray", "SFT baseline (no updates)")):
        pts = [p for p in curve if p.get(name)]
        if not pts:
            continue
        xs = [p[x] for p in pts]
        ax.plot(xs, [p[name]["success_once"] for p in pts], marker="o", color=color, label=lab)
        ax.fill_between(xs, [p[name]["success_once_ci"][0] for p in pts],
                        [p[name]["success_once_ci"][1] for p in pts], color=color, alpha=0.2)
    ax.set_xlabel({"chunks": "env chunk steps", "update": "updates"}.get(x, x))
    ax.set_ylabel("success rate (95% Wilson CI)")
    ax.set_ylim(0, 1)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def per_scene_comparison(results: dict[str, dict], key: str = "success_once") -> list[dict]:
    """Rows ``{scene_id, scene_seed, <name>_n, <name>_rate, ...}`` joining several evaluations.

    ``results`` maps a name (e.g. ``"baseline"``, ``"adapted"``) to an ``EvalResult.to_dict()``;
    the rate is that of ``key`` (``success_once`` or ``success_at_end``); scenes absent from one
    evaluation get ``n = 0`` and ``rate = nan`` there.
    """
    if key not in ("success_once", "success_at_end"):
        raise ValueError(f"per-scene rates: key must be 'success_once' or 'success_at_end', got {key!r}.")
    rows: dict[tuple[int, int], dict] = {}
    for name, res in results.items():
        for s in res.get("per_scene", []):
            row = rows.setdefault((int(s["scene_id"]), int(s["scene_seed"])),
                                  {"scene_id": int(s["scene_id"]), "scene_seed": int(s["scene_seed"])})
            row[f"{name}_n"] = int(s["n"])
            row[f"{name}_rate"] = s[key] / s["n"] if s["n"] else float("nan")
    for row in rows.values():
        for name in results:
            row.setdefault(f"{name}_n", 0)
            row.setdefault(f"{name}_rate", float("nan"))
    return [rows[k] for k in sorted(rows)]


def plot_per_scene(results: dict[str, dict], path, title: str, labels: dict[str, str] | None = None,
                   key: str = "success_once"):
    """Per-scene rates of several evaluations side by side (bars), as a PNG.

    ``labels`` names the bars of ``results``' keys in the legend (default: the keys); ``key`` is
    the rate drawn, ``success_once`` (default) or ``success_at_end``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = per_scene_comparison(results, key=key)
    names = list(results)
    fig, ax = plt.subplots(figsize=(min(14.0, max(6.0, 0.14 * len(rows) * len(names))), 3.8))
    width = 0.8 / max(1, len(names))
    colors = {"baseline": "tab:gray", "adapted": "tab:blue"}
    for i, name in enumerate(names):
        xs = [j + (i - (len(names) - 1) / 2) * width for j in range(len(rows))]
        ax.bar(xs, [r[f"{name}_rate"] for r in rows], width=width, color=colors.get(name),
               label=f"{(labels or {}).get(name, name)} ({results[name][key]:.3f} overall)")
    ax.set_xticks(range(len(rows)), [str(r["scene_id"]) for r in rows], fontsize=6)
    ax.set_xlabel("scene_id")
    ax.set_ylabel(f"{key} per scene")
    ax.set_ylim(0, 1.05)
    ax.set_title(title)
    # below the axes: inside, the legend would hide the bars of the last scenes
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=min(len(names), 5), fontsize=8,
              frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


if __name__ == "__main__":
    sys.exit(main())
