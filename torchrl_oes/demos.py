"""Expert demonstrations from ManiSkill's motion-planning solutions, stored for supervised training.

Pipeline (all on the CPU sim, one env per process):

1. plan: run the task's motion-planning solver (``mani_skill.examples.motionplanning.panda.solutions``)
   for seeds ``seed, seed+1, ...`` in a ``pd_joint_pos`` env wrapped in ManiSkill's ``RecordEpisode``
   (as ``mani_skill/examples/motionplanning/panda/run.py`` does), keeping only plans whose final
   state is a success. Failed plans (planner error / no solution / final state not a success) are
   skipped and counted.
2. convert: ManiSkill's replay tool (``mani_skill.trajectory.replay_trajectory``, Python API) replays
   the recorded joint-position trajectories in a fresh env with the target ``control_mode`` and
   ``obs_mode`` and records them again. Replays whose last step is not a success are dropped by the
   tool; they are counted as failed conversions. When ``control_mode == "pd_joint_pos"`` the same
   tool just re-simulates the actions to record the observations.
3. load: the converted trajectories become one flat TensorDict of steps (keys below), which is
   cached on disk as a TensorDict memmap.

Steps of the returned TensorDict (batch size ``[N]``, N = total number of steps):

- ``"observation"`` float32 ``[N, obs_dim]``: the obs the policy sees at that step (same as
  ``gym.make(env_id, obs_mode=obs_mode, control_mode=control_mode)`` returns);
- ``"action"`` float32 ``[N, act_dim]``: the action taken, in that control mode's env units;
- ``("next", "observation")`` float32 ``[N, obs_dim]``: obs after the action;
- ``("next", "done")``, ``("next", "terminated")`` bool ``[N, 1]``: True at each episode's last step;
- ``("next", "success")`` bool ``[N, 1]``: the task's success flag after the action;
- ``"episode"`` int64 ``[N]``: demo index 0..num_demos-1; ``"step"`` int64 ``[N]``: step in the demo;
- ``("collector", "traj_ids")`` int64 ``[N]``: = ``"episode"``;
- ``"scene_seed"`` int64 ``[N, 1]``: the env seed the demo was planned (and converted) with.

Usage::

    from torchrl_oes.demos import generate_demos
    demos = generate_demos("PushCube-v1", 50, control_mode="pd_ee_delta_pos")
    demos.data        # TensorDict above
    demos.meta        # env_id, control_mode, seeds, num_failed_plans, num_failed_conversions, ...
    demos.from_cache  # True when loaded from disk without planning

CLI: ``python -m torchrl_oes.demos --env-id PushCube-v1 -n 50 --control-mode pd_ee_delta_pos``.
"""
from __future__ import annotations

import argparse
import contextlib
import glob
import importlib
import io
import json
import os
import shutil
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_oes.envs.maniskill import _check_int

__all__ = [
    "SUPPORTED_TASKS",
    "UNSUPPORTED_SOLVERS",
    "Demos",
    "DemoGenerationError",
    "generate_demos",
    "load_demos",
    "cache_key",
    "default_cache_dir",
    "replay_open_loop",
    "verify_demos",
]

FORMAT_VERSION = 1
PLAN_CONTROL_MODE = "pd_joint_pos"
SIM_BACKEND = "physx_cpu"
_SOLUTIONS_MODULE = "mani_skill.examples.motionplanning.panda.solutions"


class _LazySolver:
    """A solver from ``mani_skill.examples.motionplanning.panda.solutions``, imported on first call
    (importing the solutions pulls in mplib/sapien, which ``import torchrl_oes.demos`` should not)."""

    def __init__(self, name: str):
        self.name = name

    def resolve(self) -> Callable:
        return getattr(importlib.import_module(_SOLUTIONS_MODULE), self.name)

    def __call__(self, env, seed=None, debug=False, vis=False):
        return self.resolve()(env, seed=seed, debug=debug, vis=vis)

    def __repr__(self) -> str:
        return f"{_SOLUTIONS_MODULE}.{self.name}"


# env id -> solver(env, seed=..., debug=False, vis=False): the Panda solutions of mani-skill 3.0.1
# (solutions/__init__.py; run.py's MP_SOLUTIONS) that run here. Measured on seeds 0.. (CPU sim):
# - PushCube, PickCube, StackCube, PullCube, PullCubeTool: plans succeed ~96-100%, and convert to
#   pd_ee_delta_pos (and pd_ee_delta_pose) ~100%.
# - LiftPegUpright, PlugCharger: the gripper must rotate, so pd_ee_delta_pos (translation only)
#   conversion fails; use control_mode="pd_ee_delta_pose" (or "pd_joint_pos").
# - PegInsertionSide, StackPyramid, PlaceSphere: the solver itself often ends in a non-success state
#   (~1/3-2/3 of seeds); use a larger max_attempts.
SUPPORTED_TASKS: dict[str, Callable] = {
    "PickCube-v1": _LazySolver("solvePickCube"),
    "PushCube-v1": _LazySolver("solvePushCube"),
    "StackCube-v1": _LazySolver("solveStackCube"),
    "PullCube-v1": _LazySolver("solvePullCube"),
    "PullCubeTool-v1": _LazySolver("solvePullCubeTool"),
    "PlaceSphere-v1": _LazySolver("solvePlaceSphere"),
    "LiftPegUpright-v1": _LazySolver("solveLiftPegUpright"),
    "PegInsertionSide-v1": _LazySolver("solvePegInsertionSide"),
    "PlugCharger-v1": _LazySolver("solvePlugCharger"),
    "StackPyramid-v1": _LazySolver("solveStackPyramid"),
}

# solvers that exist in mani-skill 3.0.1 but do not run there
UNSUPPORTED_SOLVERS: dict[str, str] = {
    "DrawTriangle-v1": "solveDrawTriangle raises TypeError in mani-skill 3.0.1 "
    "(PandaStickMotionPlanningSolver passes one argument too many to its base class)",
    "DrawSVG-v1": "needs svgpathtools (not installed) and uses the same broken PandaStick planner",
}


class DemoGenerationError(RuntimeError):
    """Not enough successful demos could be produced within ``max_attempts`` seeds."""


@dataclass
class Demos:
    """Demonstrations: ``data`` (flat TensorDict of steps), ``meta`` (json-able dict), where they are
    stored on disk and whether they came from the cache."""

    data: TensorDict
    meta: dict
    path: Path | None = None
    from_cache: bool = False

    def __len__(self) -> int:
        return self.data.batch_size[0]

    @property
    def num_episodes(self) -> int:
        return len(self.meta["episode_lengths"])

    @property
    def episode_lengths(self) -> list[int]:
        return list(self.meta["episode_lengths"])

    @property
    def obs_dim(self) -> int:
        return self.data["observation"].shape[-1]

    @property
    def action_dim(self) -> int:
        return self.data["action"].shape[-1]

    def episode(self, i: int) -> TensorDict:
        """The steps of demo ``i`` (a view-free copy)."""
        return self.data[self.data["episode"] == i]


# --------------------------------------------------------------------------------------------- #
# cache
# --------------------------------------------------------------------------------------------- #
def default_cache_dir() -> Path:
    env = os.environ.get("TORCHRL_OES_CACHE")
    if env:
        return Path(env).expanduser()
    return Path("~/.cache/torchrl_oes/demos").expanduser()


def cache_key(env_id: str, num_demos: int, seed: int, control_mode: str, obs_mode: str) -> str:
    """Folder name of a cached demo set."""
    for name, v in (("env_id", env_id), ("control_mode", control_mode), ("obs_mode", obs_mode)):
        if os.sep in v or v.startswith("."):
            raise ValueError(f"{name}={v!r} cannot be used in a cache folder name")
    return f"{env_id}__n{int(num_demos)}__seed{int(seed)}__{control_mode}__{obs_mode}"


def load_demos(path: str | os.PathLike, *, in_memory: bool = True) -> Demos:
    """Load a cached demo set folder (as written by :func:`generate_demos`)."""
    path = Path(path)
    meta = json.loads((path / "meta.json").read_text())
    meta.pop("files", None)  # the cache's own check of its files, not the demos' metadata
    td = TensorDict.load_memmap(str(path / "td"))
    if in_memory:
        td = td.to_tensordict()
    return Demos(data=td, meta=meta, path=path, from_cache=True)


def _file_sizes(td_dir: Path) -> dict[str, int]:
    """``{relative path: size}`` of every file of a memmapped tensordict folder."""
    return {str(f.relative_to(td_dir)): f.stat().st_size for f in sorted(td_dir.rglob("*")) if f.is_file()}


# the packages that plan and simulate the demos: an entry made with other versions is made again
_DEMO_STACK = ("mani_skill", "sapien", "mplib", "numpy")


def _stack_versions() -> dict[str, str | None]:
    from torchrl_oes.provenance import provenance

    packages = provenance()["packages"]
    return {name: packages.get(name) for name in _DEMO_STACK}


def _valid_cache(path: Path) -> bool:
    """A complete entry of this format: its ``meta.json`` reads, and (entries written since
    2026-12-24) it was made by the installed planning / simulation stack (``_DEMO_STACK``) and
    every data file is there at the size it was written with (a file deleted or cut short by an
    interrupted copy would otherwise load, its missing rows as zeros)."""
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    if meta.get("format_version") != FORMAT_VERSION or not (path / "td" / "meta.json").exists():
        return False
    recorded = meta.get("packages")  # entries written since 2026-12-24 record the stack that made them
    if recorded is not None and recorded != _stack_versions():
        return False
    files = meta.get("files")
    if files is None:  # an entry written before the sizes were recorded
        return True
    try:
        return _file_sizes(path / "td") == files
    except OSError:
        return False


def _fsync_tree(root: Path) -> None:
    """Flush every file under ``root`` to disk before the rename publishes it."""
    for f in root.rglob("*"):
        if f.is_file():
            fd = os.open(f, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def _store(td: TensorDict, meta: dict, cache_dir: Path, key: str, overwrite: bool = False) -> Path:
    """Write to a temp folder next to the final one, then rename it into place atomically.
    An existing entry is replaced when it is not valid or ``overwrite``; otherwise (a concurrent run
    stored the same key first) it is kept."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    final = cache_dir / key
    tmp = cache_dir / f".tmp-{key}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        tmp.mkdir()
        td.memmap(prefix=str(tmp / "td"))
        (tmp / "meta.json").write_text(json.dumps({**meta, "files": _file_sizes(tmp / "td")}, indent=2))
        _fsync_tree(tmp)
        if final.exists() and (overwrite or not _valid_cache(final)):
            # a stale (older format) or to-be-replaced entry: move it out of the way, then delete it
            trash = cache_dir / f".trash-{key}-{uuid.uuid4().hex[:8]}"
            try:
                os.rename(final, trash)
            except FileNotFoundError:  # a concurrent run moved it first
                pass
            shutil.rmtree(trash, ignore_errors=True)
        try:
            os.rename(tmp, final)
        except OSError:
            if not _valid_cache(final):  # someone else won the race with a valid entry: keep theirs
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


# --------------------------------------------------------------------------------------------- #
# generation
# --------------------------------------------------------------------------------------------- #
def _check_env_id(env_id: str) -> None:
    if env_id not in SUPPORTED_TASKS:
        why = f" ({UNSUPPORTED_SOLVERS[env_id]})" if env_id in UNSUPPORTED_SOLVERS else ""
        raise ValueError(
            f"No usable motion-planning solver for env id {env_id!r}{why}. "
            f"Supported tasks: {', '.join(sorted(SUPPORTED_TASKS))}"
        )


@dataclass
class _Stats:
    attempts: int = 0
    failed_plans: list = field(default_factory=list)  # [{"seed", "reason"}]
    failed_conversions: list = field(default_factory=list)  # [seed]
    planned_lengths: dict = field(default_factory=dict)  # seed -> pd_joint_pos steps
    plan_time: float = 0.0
    convert_time: float = 0.0


def _plan_round(
    env_id: str, seeds: Sequence[int], need: int, out_dir: Path, name: str, stats: _Stats, pbar
) -> list[int]:
    """Run the solver for ``seeds`` in order until ``need`` successful plans; returns their seeds.
    Successful plans are recorded to ``out_dir/name.h5`` (pd_joint_pos, RecordEpisode)."""
    import gymnasium as gym

    import mani_skill.envs  # noqa: F401  (registers the envs)
    from mani_skill.utils.wrappers.record import RecordEpisode

    solve = SUPPORTED_TASKS[env_id]
    t0 = time.perf_counter()
    env = gym.make(
        env_id,
        obs_mode="none",
        control_mode=PLAN_CONTROL_MODE,
        render_mode="rgb_array",
        sim_backend=SIM_BACKEND,
        # rebuild the scene at every reset: an episode then does not depend on the episodes run
        # before it in the same env (PhysX keeps contact state across plain resets, so the same
        # seed + actions diverge by up to ~0.2 in the obs after contact otherwise). The kwarg is
        # stored in the trajectory json, so the replay tool's envs do the same.
        reconfiguration_freq=1,
    )
    env = RecordEpisode(
        env,
        output_dir=str(out_dir),
        trajectory_name=name,
        save_video=False,
        source_type="motionplanning",
        source_desc="official motion planning solution from ManiSkill contributors",
        record_reward=False,
        save_on_reset=False,
    )
    planned: list[int] = []
    try:
        for s in seeds:
            if len(planned) >= need:
                break
            stats.attempts += 1
            buf = io.StringIO()
            try:
                with contextlib.redirect_stdout(buf):
                    res = solve(env, seed=int(s), debug=False, vis=False)
            except Exception as e:  # the planners raise on some scenes; run.py treats it as a failure
                res, reason = -1, f"solver raised {type(e).__name__}: {e}"
            else:
                reason = buf.getvalue().strip().splitlines()[-1:] or ["solver returned -1"]
                reason = reason[0]
            if isinstance(res, int) and res == -1:
                ok = False
            else:
                ok = bool(np.asarray(res[-1]["success"]).reshape(-1)[0])
                reason = "plan executed but the final state is not a success"
            if ok:
                stats.planned_lengths[int(s)] = int(np.asarray(res[-1]["elapsed_steps"]).reshape(-1)[0])
                env.flush_trajectory()
                planned.append(int(s))
                if pbar is not None:
                    pbar.update(1)
            else:
                if getattr(env, "_trajectory_buffer", None) is not None:  # None: never reset
                    env.flush_trajectory(save=False)
                stats.failed_plans.append({"seed": int(s), "reason": reason})
            if pbar is not None:
                pbar.set_postfix(failed_plans=len(stats.failed_plans), refresh=False)
    finally:
        env.close()
        stats.plan_time += time.perf_counter() - t0
    return planned


def _convert_round(h5_path: Path, control_mode: str, obs_mode: str, stats: _Stats, verbose: bool) -> Path:
    """Replay ``h5_path`` with ManiSkill's replay tool into ``control_mode``/``obs_mode``; returns the
    new .h5 (only successful replays are in it)."""
    from mani_skill.trajectory import replay_trajectory as rt

    t0 = time.perf_counter()
    args = rt.Args(
        traj_path=str(h5_path),
        sim_backend=SIM_BACKEND,
        obs_mode=obs_mode,
        target_control_mode=None if control_mode == PLAN_CONTROL_MODE else control_mode,
        save_traj=True,
        save_video=False,
        allow_failure=False,
        num_envs=1,
    )
    out = io.StringIO()
    redirect = contextlib.nullcontext() if verbose else contextlib.ExitStack()
    if not verbose:
        redirect.enter_context(contextlib.redirect_stdout(out))
        redirect.enter_context(contextlib.redirect_stderr(out))
    try:
        with redirect:
            rt.main(args)
    finally:
        stats.convert_time += time.perf_counter() - t0
    stem = h5_path.stem
    matches = sorted(glob.glob(str(h5_path.parent / f"{stem}.{obs_mode}.{control_mode}.*.h5")))
    if len(matches) != 1:
        raise RuntimeError(
            f"replay_trajectory produced {matches} for {h5_path}; its output was:\n{out.getvalue()[-3000:]}"
        )
    return Path(matches[0])


def _read_h5(h5_path: Path) -> dict[int, dict]:
    """seed -> {"obs" [T+1, D], "actions" [T, A], "success" [T]} of every trajectory in the file."""
    import h5py

    meta = json.loads(h5_path.with_suffix(".json").read_text())
    out = {}
    with h5py.File(h5_path, "r") as f:
        for ep in meta["episodes"]:
            g = f[f"traj_{ep['episode_id']}"]
            if not isinstance(g["obs"], h5py.Dataset):
                raise NotImplementedError(
                    "only obs modes with a flat array observation (e.g. 'state') can be loaded as a "
                    f"flat TensorDict; got a dict observation with keys {list(g['obs'].keys())}"
                )
            T = int(ep["elapsed_steps"])
            actions = np.asarray(g["actions"][:], dtype=np.float32)
            obs = np.asarray(g["obs"][:], dtype=np.float32)
            success = np.asarray(g["success"][:], dtype=bool) if "success" in g else np.zeros(T, bool)
            if actions.shape[0] != T or obs.shape[0] != T + 1:
                raise ValueError(
                    f"{h5_path}: episode {ep.get('episode_id', '?')} records {T} steps but has "
                    f"{actions.shape[0]} actions and {obs.shape[0]} observations (expected {T} and "
                    f"{T + 1}): the trajectory file is damaged or from another writer."
                )
            out[int(ep["episode_seed"])] = dict(obs=obs, actions=actions, success=success)
    return out


def _to_tensordict(episodes: list[tuple[int, dict]]) -> TensorDict:
    obs, nobs, act, succ, done, epi, step, seeds = [], [], [], [], [], [], [], []
    for i, (s, ep) in enumerate(episodes):
        T = ep["actions"].shape[0]
        obs.append(ep["obs"][:-1])
        nobs.append(ep["obs"][1:])
        act.append(ep["actions"])
        succ.append(ep["success"].reshape(T, 1))
        d = np.zeros((T, 1), bool)
        d[-1] = True
        done.append(d)
        epi.append(np.full(T, i, np.int64))
        step.append(np.arange(T, dtype=np.int64))
        seeds.append(np.full((T, 1), s, np.int64))
    cat = lambda xs: torch.from_numpy(np.concatenate(xs, 0))  # noqa: E731
    episode = cat(epi)
    done_t = cat(done)
    n = episode.shape[0]
    return TensorDict(
        {
            "observation": cat(obs),
            "action": cat(act),
            "episode": episode,
            "step": cat(step),
            "scene_seed": cat(seeds),
            ("collector", "traj_ids"): episode.clone(),
            ("next", "observation"): cat(nobs),
            ("next", "done"): done_t,
            ("next", "terminated"): done_t.clone(),
            ("next", "success"): cat(succ),
        },
        batch_size=[n],
    )


def generate_demos(
    env_id: str,
    num_demos: int,
    *,
    seed: int = 0,
    control_mode: str = "pd_ee_delta_pos",
    obs_mode: str = "state",
    cache_dir: str | os.PathLike | None = None,
    max_attempts: int | None = None,
    progress: bool = True,
    use_cache: bool = True,
    verbose: bool = False,
) -> Demos:
    """Motion-planning demos for ``env_id`` in ``control_mode`` (see the module docstring).

    Seeds ``seed, seed+1, ...`` are tried in order until ``num_demos`` of them give a successful
    plan *and* a successful conversion; at most ``max_attempts`` seeds (default ``3 * num_demos``)
    are tried, then :class:`DemoGenerationError` is raised. The result is cached under
    ``cache_dir/<cache_key(...)>`` (default :func:`default_cache_dir`); a later call with the same
    (env_id, num_demos, seed, control_mode, obs_mode) loads it without planning
    (``Demos.from_cache``). ``use_cache=False`` regenerates (and overwrites the entry).
    """
    _check_env_id(env_id)
    _check_int(num_demos, "num_demos", 1)
    _check_int(seed, "seed")
    if max_attempts is not None and _check_int(max_attempts, "max_attempts") < num_demos:
        raise ValueError(f"max_attempts must be >= num_demos={num_demos}, got {max_attempts}")
    for name, value in (("control_mode", control_mode), ("obs_mode", obs_mode)):
        if not isinstance(value, str):
            raise TypeError(f"{name} must be a str, got {value!r}")
    max_attempts = 3 * num_demos if max_attempts is None else int(max_attempts)
    cache_dir = default_cache_dir() if cache_dir is None else Path(cache_dir).expanduser()
    key = cache_key(env_id, num_demos, seed, control_mode, obs_mode)
    final = cache_dir / key
    if use_cache and _valid_cache(final):
        return load_demos(final)

    stats = _Stats()
    kept: list[tuple[int, dict]] = []
    next_seed = int(seed)
    t_start = time.perf_counter()
    pbar = None
    if progress:
        from tqdm.auto import tqdm

        pbar = tqdm(total=num_demos, desc=f"{env_id}: planning", unit="demo")
    try:
        with tempfile.TemporaryDirectory(prefix="torchrl_oes_demos_") as tmp:
            tmp = Path(tmp)
            rnd = 0
            while len(kept) < num_demos and stats.attempts < max_attempts:
                need = num_demos - len(kept)
                seeds = range(next_seed, int(seed) + max_attempts)
                planned = _plan_round(env_id, seeds, need, tmp, f"round{rnd}", stats, pbar)
                next_seed = int(seed) + stats.attempts
                if planned:
                    if pbar is not None:
                        pbar.set_description(f"{env_id}: converting to {control_mode}")
                    conv = _convert_round(tmp / f"round{rnd}.h5", control_mode, obs_mode, stats, verbose)
                    converted = _read_h5(conv)
                    for s in planned:
                        if s in converted:
                            kept.append((s, converted[s]))
                        else:
                            stats.failed_conversions.append(s)
                    if pbar is not None:  # the bar counted successful plans; keep the converted ones
                        pbar.n = len(kept)
                        pbar.set_description(f"{env_id}: planning" if len(kept) < num_demos else f"{env_id}: done")
                        pbar.set_postfix(
                            failed_plans=len(stats.failed_plans),
                            failed_conversions=len(stats.failed_conversions),
                        )
                rnd += 1
    finally:
        if pbar is not None:
            pbar.close()

    if len(kept) < num_demos:
        raise DemoGenerationError(
            f"{env_id}: only {len(kept)}/{num_demos} demos after trying {stats.attempts} seeds "
            f"({seed}..{seed + stats.attempts - 1}; max_attempts={max_attempts}): "
            f"{len(stats.failed_plans)} failed plans, {len(stats.failed_conversions)} failed "
            f"conversions to {control_mode}. First failures: {stats.failed_plans[:3]}"
        )

    kept = kept[:num_demos]
    td = _to_tensordict(kept)
    lengths = [int(ep["actions"].shape[0]) for _, ep in kept]
    first_success = [
        int(np.argmax(ep["success"])) + 1 if ep["success"].any() else -1 for _, ep in kept
    ]
    total = time.perf_counter() - t_start
    meta = dict(
        format_version=FORMAT_VERSION,
        env_id=env_id,
        num_demos=num_demos,
        seed=int(seed),
        control_mode=control_mode,
        obs_mode=obs_mode,
        plan_control_mode=PLAN_CONTROL_MODE,
        sim_backend=SIM_BACKEND,
        seeds=[s for s, _ in kept],
        num_attempts=stats.attempts,
        num_failed_plans=len(stats.failed_plans),
        failed_plans=stats.failed_plans,
        num_failed_conversions=len(stats.failed_conversions),
        failed_conversions=stats.failed_conversions,
        episode_lengths=lengths,
        # steps until the success flag first turned on (the demo continues after that)
        first_success_steps=first_success,
        planned_lengths=[stats.planned_lengths[s] for s, _ in kept],
        max_episode_length=max(lengths),
        num_steps=int(td.batch_size[0]),
        packages=_stack_versions(),
        obs_dim=int(td["observation"].shape[-1]),
        action_dim=int(td["action"].shape[-1]),
        plan_time_s=round(stats.plan_time, 3),
        convert_time_s=round(stats.convert_time, 3),
        total_time_s=round(total, 3),
        created=time.strftime("%Y-%m-%dT%H:%M:%S"),
    )
    path = _store(td, meta, cache_dir, key, overwrite=not use_cache)
    return Demos(data=td, meta=meta, path=path, from_cache=False)


# --------------------------------------------------------------------------------------------- #
# verification
# --------------------------------------------------------------------------------------------- #
def replay_open_loop(
    env_id: str,
    actions: np.ndarray | torch.Tensor,
    seed: int,
    *,
    control_mode: str = "pd_ee_delta_pos",
    obs_mode: str = "state",
    env=None,
) -> dict[str, Any]:
    """Reset a (fresh, unless ``env`` is given) env with ``seed`` and run ``actions`` open loop.
    Returns ``success_at_end``, ``success_once``, ``first_success_step`` and the observations
    ``obs`` [T+1, D] (float32 numpy)."""
    import gymnasium as gym

    import mani_skill.envs  # noqa: F401

    own = env is None
    if own:
        env = gym.make(env_id, obs_mode=obs_mode, control_mode=control_mode, sim_backend=SIM_BACKEND)
    try:
        actions = torch.as_tensor(actions, dtype=torch.float32)
        o, _ = env.reset(seed=int(seed))
        obs = [np.asarray(o, dtype=np.float32).reshape(-1)]
        success = []
        for a in actions:
            o, _, _, _, info = env.step(a)
            obs.append(np.asarray(o, dtype=np.float32).reshape(-1))
            success.append(bool(np.asarray(info["success"]).reshape(-1)[0]))
    finally:
        if own:
            env.close()
    success = np.asarray(success)
    return dict(
        success_at_end=bool(success[-1]),
        success_once=bool(success.any()),
        first_success_step=int(np.argmax(success)) + 1 if success.any() else -1,
        obs=np.stack(obs),
    )


def verify_demos(demos: Demos, episodes: Sequence[int] | None = None) -> list[dict[str, Any]]:
    """Replay demos open loop, each in a fresh env reset with its seed; per episode: success flags and
    the max abs difference between replayed and stored observations."""
    meta = demos.meta
    episodes = range(demos.num_episodes) if episodes is None else episodes
    out = []
    for i in episodes:
        ep = demos.episode(i)
        s = int(meta["seeds"][i])
        r = replay_open_loop(
            meta["env_id"], ep["action"], s, control_mode=meta["control_mode"], obs_mode=meta["obs_mode"]
        )
        stored = torch.cat([ep["observation"], ep["next", "observation"][-1:]]).numpy()
        out.append(
            dict(
                episode=int(i),
                seed=s,
                length=int(ep.batch_size[0]),
                success_at_end=r["success_at_end"],
                success_once=r["success_once"],
                first_success_step=r["first_success_step"],
                obs0_max_abs_diff=float(np.abs(r["obs"][0] - stored[0]).max()),
                obs_max_abs_diff=float(np.abs(r["obs"] - stored).max()),
            )
        )
    return out


# --------------------------------------------------------------------------------------------- #
# CLI
# --------------------------------------------------------------------------------------------- #
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m torchrl_oes.demos",
        description="Generate (or load from cache) motion-planning demos for a ManiSkill task.",
    )
    p.add_argument("--env-id", "-e", default="PushCube-v1", help=f"one of {sorted(SUPPORTED_TASKS)}")
    p.add_argument("--num-demos", "-n", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--control-mode", "-c", default="pd_ee_delta_pos")
    p.add_argument("--obs-mode", "-o", default="state")
    p.add_argument("--cache-dir", default=None, help="default: $TORCHRL_OES_CACHE or ~/.cache/torchrl_oes/demos")
    p.add_argument("--max-attempts", type=int, default=None, help="default: 3 * num_demos")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--force", action="store_true", help="regenerate even if cached")
    p.add_argument("--verify", type=int, default=0, metavar="K", help="replay the first K demos open loop")
    p.add_argument("--verbose", action="store_true", help="show the replay tool's output")
    a = p.parse_args(argv)

    try:
        demos = generate_demos(
            a.env_id,
            a.num_demos,
            seed=a.seed,
            control_mode=a.control_mode,
            obs_mode=a.obs_mode,
            cache_dir=a.cache_dir,
            max_attempts=a.max_attempts,
            progress=not a.no_progress,
            use_cache=not a.force,
            verbose=a.verbose,
        )
    except (ValueError, DemoGenerationError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    m = demos.meta
    lengths = np.asarray(m["episode_lengths"])
    print(f"{'loaded from cache' if demos.from_cache else 'generated'}: {demos.path}")
    print(
        f"{m['env_id']} {m['control_mode']}/{m['obs_mode']}: {demos.num_episodes} demos, {m['num_steps']} steps, "
        f"obs_dim={m['obs_dim']} action_dim={m['action_dim']}"
    )
    print(
        f"seeds tried: {m['num_attempts']} ({m['seed']}..{m['seed'] + m['num_attempts'] - 1}); "
        f"failed plans: {m['num_failed_plans']}; failed conversions: {m['num_failed_conversions']}"
    )
    print(
        f"episode length min/mean/max: {lengths.min()}/{lengths.mean():.1f}/{lengths.max()} "
        f"(first success at step min/mean/max: {min(m['first_success_steps'])}/"
        f"{np.mean(m['first_success_steps']):.1f}/{max(m['first_success_steps'])})"
    )
    print(
        f"time: plan {m['plan_time_s']:.1f}s, convert {m['convert_time_s']:.1f}s, total {m['total_time_s']:.1f}s "
        f"({m['total_time_s'] / demos.num_episodes:.2f}s/demo, at generation)"
    )
    if a.verify:
        res = verify_demos(demos, range(min(a.verify, demos.num_episodes)))
        ok = sum(r["success_at_end"] for r in res)
        print(f"open-loop replay in fresh envs: {ok}/{len(res)} succeed at the end")
        for r in res:
            print("  ", r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
