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

__all__ = ["LOGGERS", "check_bool", "check_int", "check_positive", "check_run_settings"]

#: the TorchRL logger backends the recipes accept (``none`` / ``""``: no logger)
LOGGERS = ("csv", "tensorboard", "wandb", "mlflow", "trackio", "none", "")


def _get(cfg: DictConfig, key: str) -> Any:
    return OmegaConf.select(cfg, key, default=None)


def check_int(cfg: DictConfig, key: str, minimum: int, *, optional: bool = False) -> None:
    """``key`` holds an int (not a bool, not ``2.5``) ``>= minimum`` (or null with ``optional``)."""
    value = _get(cfg, key)
    if optional and value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        null = "null or " if optional else ""
        raise ValueError(f"{key} must be {null}an int >= {minimum}, got {value!r}.")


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


def _check_scenes(cfg: DictConfig) -> None:
    from torchrl_oes.envs.scenes import SceneConfig

    scenes = cfg.env.scenes
    mode = scenes.get("mode", None)
    if mode not in ("fixed", "pool", "random"):
        raise ValueError(f"env.scenes.mode must be fixed, pool or random, got {mode!r}.")
    if mode == "random":
        return
    check_int(cfg, "env.scenes.seed", 0)
    spec: dict[str, Any] = {"mode": mode, "seed": scenes.seed}
    if mode == "pool":
        check_int(cfg, "env.scenes.num_scenes", 1)
        spec.update(num_scenes=scenes.num_scenes, order=scenes.get("order", "cycle"))
    try:
        SceneConfig.from_any(spec)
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
    if _get(cfg, "eval.num_envs") is not None:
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
    backend = _get(cfg, "logger.backend")
    if backend not in (*LOGGERS, None):
        raise ValueError(f"logger.backend must be one of {[b for b in LOGGERS if b]}, got {backend!r}.")
    _check_scenes(cfg)
