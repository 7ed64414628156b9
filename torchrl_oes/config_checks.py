"""Config checks the recipes share: one clear error that names the key, before any work starts.

The Online-ES, PPO and GRPO recipes read the same ``env`` / ``eval`` / ``logger`` sections; a bad
value there (a string where a number belongs, ``2.5`` envs, an infinite lr, a negative seed, a
scene pool of 0 scenes) used to surface late -- after demos and SFT, or in an env worker's
traceback -- or not at all (``int(2.5)`` truncates). :func:`check_run_settings` checks them up front.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from omegaconf import DictConfig, OmegaConf

__all__ = [
    "LOGGERS", "check_bool", "check_int", "check_logger", "check_positive", "check_run_settings", "is_int", "require_int",
    "scenes_from_cfg",
]

#: the TorchRL logger backends the recipes accept (``none`` / ``""``: no logger)
LOGGERS = ("csv", "tensorboard", "wandb", "mlflow", "trackio", "none", "")


_ABSENT = object()


def _get(cfg: DictConfig, key: str, default: Any = None) -> Any:
    return OmegaConf.select(cfg, key, default=default)


def is_int(value: Any, minimum: int) -> bool:
    """Whether ``value`` is an int (not a bool, not ``2.5``) ``>= minimum``."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= minimum


def require_int(value: Any, name: str, minimum: int) -> None:
    """One ``ValueError`` naming ``name`` unless :func:`is_int`."""
    if not is_int(value, minimum):
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}.")


def check_int(cfg: DictConfig, key: str, minimum: int) -> None:
    """``key`` holds an int (not a bool, not ``2.5``) ``>= minimum``."""
    require_int(_get(cfg, key), key, minimum)


def check_positive(cfg: DictConfig, key: str) -> None:
    """``key`` holds a finite number ``> 0`` (an lr of ``inf`` would write NaN weights)."""
    value = _get(cfg, key)
    try:
        number = float(value) if not isinstance(value, bool) else float("nan")
    except (TypeError, ValueError):
        number = float("nan")
    if not (math.isfinite(number) and number > 0):
        raise ValueError(f"{key} must be a finite number > 0, got {value!r}.")


def check_bool(cfg: DictConfig, key: str) -> None:
    value = _get(cfg, key)
    if not isinstance(value, bool):
        raise ValueError(f"{key} must be true or false, got {value!r}.")


def check_logger(cfg: DictConfig, key: str = "logger.backend") -> None:
    """``key`` names one of :data:`LOGGERS` (or is null: no logger)."""
    backend = _get(cfg, key)
    if backend not in (*LOGGERS, None):
        raise ValueError(f"{key} must be one of {[b for b in LOGGERS if b]}, got {backend!r}.")


def scenes_from_cfg(env_cfg: DictConfig) -> dict:
    """The ``env.scenes`` section as a :class:`~torchrl_oes.envs.SceneConfig` dict (the recipes' scenes)."""
    s = env_cfg.scenes
    if s.mode == "fixed":
        return {"mode": "fixed", "seed": int(s.seed)}
    if s.mode == "pool":
        return {"mode": "pool", "seed": int(s.seed), "num_scenes": int(s.num_scenes), "order": s.order}
    if s.mode == "random":
        return {"mode": "random"}
    raise ValueError(f"env.scenes.mode must be fixed, pool or random, got {s.mode!r}.")


def _check_scenes(cfg: DictConfig) -> None:
    from torchrl_oes.envs.scenes import SceneConfig

    mode = cfg.env.scenes.get("mode", None)
    if mode not in ("fixed", "pool", "random"):
        raise ValueError(f"env.scenes.mode must be fixed, pool or random, got {mode!r}.")
    if mode != "random":
        check_int(cfg, "env.scenes.seed", 0)
    if mode == "pool":
        check_int(cfg, "env.scenes.num_scenes", 1)
    try:
        SceneConfig.from_any(scenes_from_cfg(cfg.env))
    except (TypeError, ValueError) as err:  # SceneConfig names its own fields
        raise ValueError(f"env.scenes: {err}") from None


def check_run_settings(
    cfg: DictConfig,
    *,
    seeds: Iterable[str] = (),
    positives: Iterable[str] = (),
    bools: Iterable[str] = ("env.parallel",),
) -> None:
    """The ``env`` / ``eval`` / ``logger`` settings every training recipe reads, plus its own
    ``seeds`` (ints ``>= 0``), ``positives`` (finite numbers ``> 0``: learning rates) and ``bools``."""
    check_int(cfg, "env.num_envs", 1)
    check_int(cfg, "env.max_episode_steps", 1)
    if _get(cfg, "eval.num_envs", _ABSENT) is not _ABSENT:  # null is refused, an absent key is not
        check_int(cfg, "eval.num_envs", 1)
    check_int(cfg, "eval.episodes", 1)
    check_int(cfg, "eval.final_episodes", 0)
    check_int(cfg, "eval.seed", 0)
    for key in seeds:
        check_int(cfg, key, 0)
    for key in positives:
        check_positive(cfg, key)
    for key in bools:
        if _get(cfg, key) is not None:
            check_bool(cfg, key)
    check_logger(cfg)
    _check_scenes(cfg)
