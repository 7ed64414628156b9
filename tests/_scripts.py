"""Shared test helpers: the repository's scripts (``benchmarks/*.py``, ``recipes/*.py``, ``examples/*.py``)
loaded as modules, the recipes' configs on a tiny SFT baseline, and a few spies."""
from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = str(ROOT / "recipes" / "config")

# The smallest SFT baseline the recipe tests train (cached on disk: these values key the SFT cache)
TINY_SFT = ("demos.num_demos=4", "train.steps=150")


def load_script(relpath: str) -> ModuleType:
    """The script at ``ROOT / relpath`` (e.g. ``"benchmarks/compare.py"``), imported as a module."""
    path = ROOT / relpath
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def sft_overrides(cache: Path, *, prefix: str = "", size: tuple[str, ...] = TINY_SFT,
                  max_episode_steps: int = 40) -> list[str]:
    """Overrides of the SFT config for a quick baseline cached under ``cache`` (``demos/``, ``sft/``):
    ``size`` (demos and steps), no evaluation, no logger or progress bar, ``max_episode_steps``.

    ``prefix``: ``"sft."`` inside a recipe's config; ``""`` for a benchmark's ``--sft`` arguments.
    """
    return [f"{prefix}demos.cache_dir={cache / 'demos'}", f"{prefix}cache.dir={cache / 'sft'}",
            *(f"{prefix}{o}" for o in size), f"{prefix}eval.every=0", f"{prefix}eval.final_episodes=0",
            f"{prefix}logger.backend=none", f"{prefix}logger.progress=false",
            f"{prefix}env.max_episode_steps={max_episode_steps}"]


def recipe_cfg(config_name: str, cache: Path, *overrides: str, size: tuple[str, ...] = TINY_SFT,
               max_episode_steps: int = 40):
    """``recipes/config/<config_name>.yaml`` on the SFT baseline of :func:`sft_overrides`, serial envs,
    one evaluation env and no progress bar, then ``overrides``."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name=config_name, overrides=[
            *sft_overrides(cache, prefix="sft.", size=size, max_episode_steps=max_episode_steps),
            "env.parallel=false", "eval.num_envs=1", "logger.progress=false", *overrides,
        ])


def record_returns(monkeypatch, owner, name: str) -> list:
    """Wraps ``owner.<name>`` (e.g. an env factory) so that what each call returns is kept; the list of them."""
    made, real = [], getattr(owner, name)

    def recording(*args, **kwargs):
        made.append(real(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(owner, name, recording)
    return made


class FakeClock:
    """Stands in for a module's ``time``: ``perf_counter()`` stays put until :meth:`advance` moves it."""

    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds

    def __getattr__(self, name: str):  # time.time, time.sleep, ... stay the real ones
        import time

        return getattr(time, name)


def fake_clock(monkeypatch, module: ModuleType) -> FakeClock:
    """Replaces ``module.time`` (a module that does ``import time``) by a :class:`FakeClock`."""
    clock = FakeClock()
    monkeypatch.setattr(module, "time", clock)
    return clock


def poison_adam(monkeypatch, *, first: int = 1) -> None:
    """Makes ``torch.optim.Adam.step`` fill the first parameter with NaN from its ``first``-th call
    on (a huge lr, a bad batch): the non-finite-weights guards' trigger."""
    import torch

    step, calls = torch.optim.Adam.step, []

    def poisoned_step(self, *args, **kwargs):
        out = step(self, *args, **kwargs)
        calls.append(1)
        if len(calls) >= first:
            with torch.no_grad():
                self.param_groups[0]["params"][0].fill_(float("nan"))
        return out

    monkeypatch.setattr(torch.optim.Adam, "step", poisoned_step)
