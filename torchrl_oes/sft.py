"""Supervised fine-tuning (flow-matching BC) of a :class:`~torchrl_oes.modules.FlowMatchingActor`.

The pipeline behind ``recipes/sft_maniskill.py`` (config: ``recipes/config/sft_maniskill.yaml``,
every field commented there), as plain functions so that other recipes (Online-ES) can reuse the
trained policy:

1. demos: :func:`torchrl_oes.demos.generate_demos` (motion planning, cached on disk);
2. targets: per-episode windows ``[E, T]`` chunked with TorchRL's
   :class:`~torchrl.envs.transforms.ActionChunkTransform` (``a[t..t+H-1]`` per step with its
   ``action_is_pad`` mask; the windows are per episode *and* carry ``("next", "done")``, so a
   chunk never crosses an episode boundary), see :func:`chunk_targets`;
3. model: :func:`~torchrl_oes.modules.make_flow_actor` with
   :func:`~torchrl_oes.modules.fit_normalization` on the demos (actions min/max → [-1, 1]);
4. training: :class:`~torchrl_oes.objectives.FlowMatchingBCLoss` + Adam on minibatches from a
   TorchRL replay buffer; periodic small evaluations; a TorchRL logger (``loss/flow``,
   ``eval/success_once``, ``time/...``);
5. final evaluation(s) with :func:`~torchrl_oes.evaluation.evaluate_policy`;
6. checkpoint (weights, normalization, and in ``extra`` the env id, control mode, chunk size,
   horizon, config and final evaluation) in the run dir and at a cache path keyed by the
   config (:func:`cache_path`); :func:`load_or_train_sft` returns the cached one when present.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase

from torchrl_oes.config_checks import check_logger, check_positive, require_int

__all__ = [
    "CACHE_FORMAT",
    "cache_key",
    "cache_path",
    "chunk_targets",
    "default_config",
    "load_or_train_sft",
    "load_sft_baseline",
    "load_sft_checkpoint",
    "make_config",
    "train_sft",
    "validate_config",
    "weights_fingerprint",
]

#: bump when a change of the training code makes old cached checkpoints stale
CACHE_FORMAT = 1
_CONFIG_FILE = Path(__file__).resolve().parents[1] / "recipes" / "config" / "sft_maniskill.yaml"
_KEYED_SECTIONS = ("env", "demos", "policy", "train")
_NETS = ("mlp", "dit")
_SCENES = ("fixed", "pool", "random")


# --------------------------------------------------------------------------------------------- #
# config
# --------------------------------------------------------------------------------------------- #
def default_config() -> DictConfig:
    """The recipe's default config (``recipes/config/sft_maniskill.yaml``), struct mode on."""
    if not _CONFIG_FILE.is_file():
        raise FileNotFoundError(
            f"default SFT config not found at {_CONFIG_FILE}; pass a full config instead."
        )
    cfg = OmegaConf.load(_CONFIG_FILE)
    OmegaConf.set_struct(cfg, True)
    return cfg


def make_config(overrides: Mapping | Sequence[str] | DictConfig | None = None) -> DictConfig:
    """The default config with ``overrides`` merged in.

    Args:
        overrides: a (nested) dict / DictConfig, or a list of dotlist strings
            (``["train.steps=10", "demos.num_demos=2"]``). Unknown keys raise.

    Examples:
        >>> make_config(["train.steps=10"]).train.steps
        10
    """
    cfg = default_config()
    if overrides is None:
        return cfg
    if isinstance(overrides, (list, tuple)):
        extra = OmegaConf.from_dotlist(list(overrides))
    else:
        extra = OmegaConf.create(
            OmegaConf.to_container(overrides) if isinstance(overrides, DictConfig) else dict(overrides)
        )
    try:
        return OmegaConf.merge(cfg, extra)
    except Exception as err:  # omegaconf's ConfigKeyError etc.: one clear message
        raise ValueError(f"invalid SFT config override: {err}") from err


def _as_config(cfg: Mapping | DictConfig | None) -> DictConfig:
    if cfg is None:
        return default_config()
    if isinstance(cfg, DictConfig):
        # a full config (e.g. from Hydra) is used as is; a partial one fills in the defaults
        if all(k in cfg for k in ("env", "demos", "policy", "train", "eval", "logger", "cache")):
            return cfg
        return make_config(cfg)
    return make_config(cfg)


def _check_control_mode(control_mode: Any) -> None:
    """The demos' tasks all run ManiSkill's Panda: its controllers, listed from the robot class
    (ManiSkill's own check asserts inside ``gym.make``, after demo planning has started)."""
    from mani_skill.agents.robots.panda import Panda

    try:
        modes = sorted(Panda._controller_configs.fget(Panda))
    except Exception:  # another ManiSkill layout: leave the check to gym.make
        return
    if control_mode not in modes:
        raise ValueError(f"env.control_mode must be one of Panda's controllers {modes}, got {control_mode!r}.")


def _picks_gpu_sim(backend: str) -> bool:
    """Whether ``sim_backend=backend`` runs the GPU sim (``auto``: resolved as the envs resolve it,
    without its warning), checked without requiring a GPU."""
    from torchrl_oes.envs.maniskill import _BACKEND_ALIASES, _resolve_backend

    if backend != "auto":
        return _BACKEND_ALIASES.get(backend) == "physx_cuda"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return _resolve_backend("auto") == "physx_cuda"


def validate_config(cfg: Mapping | DictConfig) -> DictConfig:
    """Checks a config before any work starts; raises ``ValueError`` naming the bad field."""
    cfg = _as_config(cfg)
    from torchrl_oes.demos import SUPPORTED_TASKS

    env = cfg.env
    if env.env_id not in SUPPORTED_TASKS:
        raise ValueError(
            f"env.env_id={env.env_id!r} has no motion-planning demos; supported: "
            f"{sorted(SUPPORTED_TASKS)}."
        )
    require_int(env.max_episode_steps, "env.max_episode_steps", 1)
    if env.get("obs_mode", "state") != "state":
        raise ValueError(
            f"env.obs_mode={env.obs_mode!r}: the SFT policy reads ManiSkill's flat state vector "
            "(obs_mode=state); pixel observations need an encoder, which this recipe does not build."
        )
    _check_control_mode(env.control_mode)
    backend = str(env.get("sim_backend", "cpu"))
    if _picks_gpu_sim(backend):
        raise ValueError(
            f"env.sim_backend={backend!r} (the GPU sim): the SFT step trains its policy on the CPU and "
            "evaluates it on the CPU sim (the demos come from it too). Keep sft.env.sim_backend=cpu and "
            "put the Online-ES / PPO / GRPO rollouts on the GPU sim with env.sim_backend=physx_cuda."
        )
    require_int(cfg.demos.num_demos, "demos.num_demos", 1)
    pol = cfg.policy
    if pol.net not in _NETS:
        raise ValueError(f"policy.net must be one of {list(_NETS)}, got {pol.net!r}.")
    require_int(pol.chunk_size, "policy.chunk_size", 1)
    require_int(pol.num_steps, "policy.num_steps", 1)
    if pol.integrator not in ("euler", "midpoint"):
        raise ValueError(f"policy.integrator must be 'euler' or 'midpoint', got {pol.integrator!r}.")
    net = pol.get(pol.net, None) or {}
    for key in ("hidden", "depth", "width", "num_heads", "time_embed_dim"):
        if key in net:
            require_int(net[key], f"policy.{pol.net}.{key}", 1)
    if pol.net == "dit" and pol.dit.width % pol.dit.num_heads:
        raise ValueError(
            f"policy.dit.width={pol.dit.width} must be divisible by policy.dit.num_heads="
            f"{pol.dit.num_heads}."
        )
    if "mlp_ratio" in net:
        check_positive(cfg, f"policy.{pol.net}.mlp_ratio")
        if not int(int(net.get("width", 1)) * float(net["mlp_ratio"])) >= 1:
            raise ValueError(
                f"policy.{pol.net}.mlp_ratio must be a finite number > 0 with int(width * mlp_ratio) "
                f">= 1, got {net['mlp_ratio']!r}."
            )
    if "time_embed_dim" in net and int(net["time_embed_dim"]) % 2:
        raise ValueError(f"policy.{pol.net}.time_embed_dim must be even (sine and cosine halves), got "
                         f"{net['time_embed_dim']!r}.")
    tr = cfg.train
    require_int(tr.steps, "train.steps", 0)
    require_int(tr.batch_size, "train.batch_size", 1)
    require_int(tr.log_every, "train.log_every", 1)
    check_positive(cfg, "train.lr")
    if tr.lr_schedule not in ("cosine", "constant"):
        raise ValueError(
            f"train.lr_schedule must be 'cosine' or 'constant', got {tr.lr_schedule!r}."
        )
    if tr.grad_clip is not None and not float(tr.grad_clip) > 0:
        raise ValueError(f"train.grad_clip must be > 0 or null, got {tr.grad_clip!r}.")
    ev = cfg.eval
    require_int(ev.every, "eval.every", 0)
    if ev.every:
        require_int(ev.episodes, "eval.episodes", 1)
    require_int(ev.final_episodes, "eval.final_episodes", 0)
    require_int(ev.num_envs, "eval.num_envs", 1)
    for name in [ev.scenes, *ev.final_scenes]:
        if name not in _SCENES:
            raise ValueError(f"eval scenes must be one of {list(_SCENES)}, got {name!r}.")
    if len(set(ev.final_scenes)) != len(ev.final_scenes):
        raise ValueError(f"eval.final_scenes has duplicates: {list(ev.final_scenes)}.")
    if ev.exploration not in ("random", "deterministic"):
        raise ValueError(
            f"eval.exploration must be 'random' or 'deterministic', got {ev.exploration!r}."
        )
    require_int(ev.seed, "eval.seed", 0)
    used = {ev.scenes} if ev.every else set()
    used |= set(ev.final_scenes) if ev.final_episodes else set()
    for name in sorted(used):
        try:  # the scene settings the evaluations will use, built now rather than after training
            _scenes(cfg, name)
        except (TypeError, ValueError) as err:
            raise ValueError(f"eval scenes {name!r}: {err}") from None
    check_logger(cfg)
    return cfg


def cache_key(cfg: Mapping | DictConfig) -> str:
    """A stable key of the sections that determine the trained weights (env, demos, policy, train).

    ``demos.cache_dir`` and ``train.log_every`` do not change the weights and are left out; the
    key also holds :data:`CACHE_FORMAT`.
    """
    cfg = _as_config(cfg)
    data = {s: OmegaConf.to_container(cfg[s], resolve=True) for s in _KEYED_SECTIONS}
    data["demos"].pop("cache_dir", None)
    data["train"].pop("log_every", None)
    pol = data["policy"]
    # only the options of the net in use matter
    pol["net_kwargs"] = pol.pop(pol["net"])
    pol.pop("dit" if pol["net"] == "mlp" else "mlp", None)
    data["format"] = CACHE_FORMAT
    blob = json.dumps(data, sort_keys=True, separators=(",", ":"))
    digest = hashlib.sha1(blob.encode()).hexdigest()[:16]
    return f"{cfg.env.env_id}__{cfg.env.control_mode}__{digest}"


def weights_fingerprint(state_dict: Mapping[str, torch.Tensor]) -> str:
    """A short hash of a state dict's names and values (same weights = same fingerprint).

    Only names and raw bytes are hashed (kept so, since results cite these fingerprints): two
    state dicts whose tensors differ only in shape or dtype with the same bytes would collide,
    which cannot happen between checkpoints of one actor architecture. Dtypes numpy lacks
    (bfloat16) are not supported.
    """
    digest = hashlib.sha256()
    for key in sorted(state_dict):
        digest.update(key.encode())
        digest.update(state_dict[key].detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def _cache_root(cfg: DictConfig) -> Path:
    if cfg.cache.dir:
        return Path(str(cfg.cache.dir)).expanduser()
    env = os.environ.get("TORCHRL_OES_SFT_CACHE")
    if env:
        return Path(env).expanduser()
    return Path("~/.cache/torchrl_oes/sft").expanduser()


def cache_path(cfg: Mapping | DictConfig) -> Path:
    """Where the checkpoint of this config is cached: ``<cache.dir>/<cache_key>/actor.pt``."""
    cfg = _as_config(cfg)
    return _cache_root(cfg) / cache_key(cfg) / "actor.pt"


# --------------------------------------------------------------------------------------------- #
# data
# --------------------------------------------------------------------------------------------- #
def chunk_targets(
    demos: TensorDictBase,
    chunk_size: int,
    *,
    chunk_key: str = "action_chunk",
    pad_key: str = "action_is_pad",
) -> TensorDict:
    """Chunk targets for every demo step, from a flat TensorDict of steps.

    The steps are grouped by ``"episode"`` (ordered by ``"step"``) into windows ``[E, T_max]``
    padded after each episode's end; ``("next", "done")`` is ``True`` at each episode's last step
    (and on the padding). TorchRL's
    :class:`~torchrl.envs.transforms.ActionChunkTransform` then builds, for every step ``t``, the
    chunk ``a[t], ..., a[t+H-1]``; steps past the episode end repeat its last action and are
    flagged in ``pad_key`` (the loss masks them). Chunks never cross episodes: each row is one
    episode and the done flag cuts it. Padding rows are dropped at the end.

    Args:
        demos: flat steps with ``"observation"``, ``"action"`` (env units), ``"episode"``,
            ``"step"`` (as returned by :func:`~torchrl_oes.demos.generate_demos`).
        chunk_size: ``H``.

    Keyword Args:
        chunk_key: where the chunk ``[M, H, action_dim]`` goes. Defaults to ``"action_chunk"``.
        pad_key: the padding mask ``[M, H]``. Defaults to ``"action_is_pad"``.

    Returns:
        ``TensorDict`` of batch ``[M]`` (M = number of demo steps) with ``"observation"``,
        ``"action"`` (the step's own action), ``chunk_key``, ``pad_key``, ``"episode"``,
        ``"step"``.
    """
    from torchrl.envs.transforms import ActionChunkTransform

    demos = getattr(demos, "data", demos)  # a Demos object or its TensorDict
    require_int(chunk_size, "chunk_size", 1)
    episode = demos["episode"].reshape(-1).long()
    step = demos["step"].reshape(-1).long()
    order = torch.argsort(episode * (int(step.max()) + 1) + step)
    demos = demos[order]
    episode, step = episode[order], step[order]
    ids, lengths = torch.unique_consecutive(episode, return_counts=True)
    num_eps, t_max = ids.numel(), int(lengths.max())
    row = torch.repeat_interleave(torch.arange(num_eps), lengths)
    col = torch.cat([torch.arange(int(n)) for n in lengths])
    first = torch.repeat_interleave(step[torch.cumsum(lengths, 0) - lengths], lengths)
    if not torch.equal(col, step - first):
        raise ValueError("chunk_targets: demo steps are not contiguous within an episode.")
    obs = demos["observation"]
    act = demos["action"]
    windows = TensorDict(
        {
            "observation": obs.new_zeros(num_eps, t_max, *obs.shape[1:]),
            "action": act.new_zeros(num_eps, t_max, *act.shape[1:]),
            ("next", "done"): torch.ones(num_eps, t_max, 1, dtype=torch.bool),
        },
        batch_size=[num_eps, t_max],
    )
    valid = torch.zeros(num_eps, t_max, dtype=torch.bool)
    valid[row, col] = True
    windows["observation"][row, col] = obs
    windows["action"][row, col] = act
    done = torch.zeros(num_eps, t_max, 1, dtype=torch.bool)
    done[~valid] = True
    done[torch.arange(num_eps), lengths - 1] = True
    windows["next", "done"] = done
    transform = ActionChunkTransform(
        chunk_size, action_key="action", chunk_key=chunk_key, pad_key=pad_key, done_key="done"
    )
    windows = transform(windows)
    out = TensorDict(
        {
            "observation": windows["observation"][valid],
            "action": windows["action"][valid],
            chunk_key: windows[chunk_key][valid],
            pad_key: windows[pad_key][valid],
            "episode": ids[row],
            "step": col,
        },
        batch_size=[int(valid.sum())],
    )
    return out


# --------------------------------------------------------------------------------------------- #
# training
# --------------------------------------------------------------------------------------------- #
def _make_actor(cfg: DictConfig, obs_dim: int, action_dim: int):
    from torchrl_oes.modules import make_flow_actor

    pol = cfg.policy
    net_kwargs = dict(OmegaConf.to_container(pol[pol.net], resolve=True))
    return make_flow_actor(
        obs_dim,
        action_dim,
        int(pol.chunk_size),
        pol.net,
        num_steps=int(pol.num_steps),
        integrator=pol.integrator,
        **net_kwargs,
    )


def _default_run_dir() -> Path:
    try:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            return Path(HydraConfig.get().runtime.output_dir)
    except Exception:  # noqa: BLE001  (hydra absent or not running)
        pass
    return Path("outputs") / "sft_maniskill" / time.strftime("%Y-%m-%d_%H-%M-%S")


def _scenes(cfg: DictConfig, name: str):
    from torchrl_oes.evaluation import scene_config

    ev = cfg.eval
    seed = ev.fixed_scene_seed if name == "fixed" else ev.pool_seed
    return scene_config(name, scene_seed=int(seed), num_scenes=int(ev.num_scenes))


def _make_eval_env(cfg: DictConfig, actor, scenes_name: str):
    from torchrl_oes.evaluation import make_policy_env

    env = cfg.env
    return make_policy_env(
        actor,
        env.env_id,
        num_envs=int(cfg.eval.num_envs),
        scenes=_scenes(cfg, scenes_name),
        control_mode=env.control_mode,
        obs_mode=env.obs_mode,
        sim_backend=env.sim_backend,
        max_episode_steps=int(env.max_episode_steps),
        parallel=bool(cfg.eval.parallel),
    )


def _evaluate(cfg: DictConfig, actor, env, episodes: int, label: str):
    from torchrl_oes.evaluation import evaluate_policy

    return evaluate_policy(
        actor,
        env,
        num_episodes=int(episodes),
        seed=int(cfg.eval.seed),
        exploration_type=cfg.eval.exploration,
        progress=bool(cfg.eval.progress),
        label=label,
    )


def _atomic_save(actor, path: Path, extra: dict) -> None:
    bad = [name for name, p in actor.named_parameters() if not torch.isfinite(p).all()]
    if bad:  # a cache entry of NaN weights would be handed to every later run
        raise FloatingPointError(
            f"SFT: the trained weights are not finite ({len(bad)} tensors, e.g. {bad[0]}); not saved "
            f"to {path}. Lower train.lr or set train.grad_clip."
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".actor-", suffix=".pt", dir=path.parent)
    os.close(fd)
    try:
        actor.save_checkpoint(tmp, extra=extra)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def train_sft(
    cfg: Mapping | DictConfig | None = None,
    *,
    run_dir: str | os.PathLike | None = None,
    overwrite: bool = False,
) -> tuple[Any, Path, dict]:
    """Runs the whole SFT pipeline (see the module docstring) and returns its products.

    Args:
        cfg: the recipe config (a Hydra ``DictConfig``, or a partial dict / dotlist merged onto
            :func:`default_config`). Validated first (:func:`validate_config`): a bad field raises
            ``ValueError`` before any demo, env or model is built.

    Keyword Args:
        run_dir: where logs and ``actor.pt`` go; defaults to ``cfg.run_dir``, Hydra's run dir, or
            ``./outputs/sft_maniskill/<time>``.
        overwrite: write over the ``actor.pt`` of an earlier run in ``run_dir`` (its logs are
            appended to). Defaults to ``False``: such a run dir is refused (``FileExistsError``)
            before any work.

    Returns:
        ``(actor, checkpoint_path, eval_results)``: the trained
        :class:`~torchrl_oes.modules.FlowMatchingActor` (eval mode), the checkpoint in the run
        dir (a copy is written to :func:`cache_path`), and ``{scenes_name: EvalResult}`` of the
        final evaluations (``eval.final_scenes``; empty when ``eval.final_episodes=0``).
    """
    from tqdm.auto import tqdm
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers.samplers import RandomSampler
    from torchrl.record.loggers import get_logger

    from torchrl_oes.demos import generate_demos
    from torchrl_oes.modules import fit_normalization
    from torchrl_oes.objectives import FlowMatchingBCLoss

    if not isinstance(overwrite, bool):
        raise TypeError(f"train_sft: overwrite must be True or False, got {overwrite!r}.")
    cfg = validate_config(cfg)
    t_start = time.perf_counter()
    run_dir = Path(run_dir or cfg.run_dir or _default_run_dir())
    if not overwrite and (run_dir / "actor.pt").is_file():
        raise FileExistsError(
            f"run_dir {run_dir} already holds an SFT run (actor.pt); a new one would overwrite its "
            "checkpoint and append to its logs. Choose another run_dir (or remove its actor.pt; "
            "in Python: train_sft(..., overwrite=True))."
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    backend = "none" if cfg.logger.backend is None else str(cfg.logger.backend)
    logger = None
    if backend not in ("none", ""):
        logger = get_logger(backend, logger_name=str(run_dir), experiment_name=cfg.logger.exp_name)

    def log(metrics: Mapping[str, float], step: int) -> None:
        if logger is not None:
            for name, value in metrics.items():
                logger.log_scalar(name, float(value), step=step)

    # ---- demos -> chunk targets
    t0 = time.perf_counter()
    env_cfg = cfg.env
    demos = generate_demos(
        env_cfg.env_id,
        int(cfg.demos.num_demos),
        seed=int(cfg.demos.seed),
        control_mode=env_cfg.control_mode,
        obs_mode=env_cfg.obs_mode,
        cache_dir=cfg.demos.cache_dir,
        progress=bool(cfg.logger.progress),
    )
    timings["time/demos_s"] = time.perf_counter() - t0
    lengths = demos.episode_lengths
    if max(lengths) > int(env_cfg.max_episode_steps):
        warnings.warn(
            f"env.max_episode_steps={env_cfg.max_episode_steps} is shorter than the longest demo "
            f"({max(lengths)} steps): the policy cannot finish the task the way the demos do.",
            stacklevel=2,
        )
    horizon = int(cfg.policy.chunk_size)
    data = chunk_targets(demos.data, horizon)

    # ---- model
    torch.manual_seed(int(cfg.train.seed))
    actor = _make_actor(cfg, demos.obs_dim, demos.action_dim)
    fit_normalization(actor, demos.data["observation"], demos.data["action"])
    loss_fn = FlowMatchingBCLoss(actor)
    loss_fn.set_keys(action="action_chunk", action_is_pad="action_is_pad")
    optim = torch.optim.Adam(
        actor.action_expert.parameters(), lr=float(cfg.train.lr),
        weight_decay=float(cfg.train.weight_decay),
    )
    schedule = None
    if cfg.train.lr_schedule == "cosine" and int(cfg.train.steps) > 0:
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=int(cfg.train.steps))
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(data.batch_size[0]),
        sampler=RandomSampler(),
        batch_size=int(cfg.train.batch_size),
    )
    buffer.extend(data.select("observation", "action_chunk", "action_is_pad"))

    # ---- training loop
    steps = int(cfg.train.steps)
    every = int(cfg.eval.every)
    eval_env = None
    history: list[dict] = []
    train_time = eval_time = 0.0
    last_loss = float("nan")
    bar = tqdm(total=steps, desc="sft", unit="step", disable=not cfg.logger.progress)
    try:
        actor.train()
        running, count = 0.0, 0
        for step in range(1, steps + 1):
            t0 = time.perf_counter()
            batch = buffer.sample()
            loss = loss_fn(batch)["loss_flow"]
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"SFT: the flow-matching loss is {float(loss)} at step {step} (train.lr={cfg.train.lr}); "
                    "nothing was saved. Lower train.lr or set train.grad_clip."
                )
            optim.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.train.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(
                    actor.action_expert.parameters(), float(cfg.train.grad_clip)
                )
            optim.step()
            if schedule is not None:
                schedule.step()
            train_time += time.perf_counter() - t0
            running += float(loss.detach())
            count += 1
            if step % int(cfg.train.log_every) == 0 or step == steps:
                last_loss = running / count
                log({"loss/flow": last_loss, "time/train_s": train_time,
                     "time/train_steps_per_s": step / max(train_time, 1e-9)}, step)
                bar.set_postfix(loss_flow=f"{last_loss:.4f}", refresh=False)
                running, count = 0.0, 0
            bar.update(1)
            if every and (step % every == 0) and step != steps:
                t0 = time.perf_counter()
                if eval_env is None:
                    eval_env = _make_eval_env(cfg, actor, cfg.eval.scenes)
                res = _evaluate(cfg, actor, eval_env, int(cfg.eval.episodes), cfg.eval.scenes)
                actor.train()
                eval_time += time.perf_counter() - t0
                log({**res.metrics("eval/"), "time/eval_s": eval_time}, step)
                history.append({"step": step, **res.to_dict(episodes=False)})
                bar.write(f"step {step}: loss_flow {last_loss:.4f}, success_once "
                          f"{res.success_once:.2f} ({res.num_episodes} ep, {cfg.eval.scenes})")
    finally:
        bar.close()
        if eval_env is not None:
            eval_env.close()
    actor.eval()
    timings["time/train_s"] = train_time
    timings["time/train_steps_per_s"] = steps / train_time if train_time > 0 else float("nan")

    # ---- the trained policy on disk (and in the cache) before the final evaluation: a failing
    # evaluation does not lose the training; saved again below with its results
    extra = _checkpoint_extra(cfg, horizon, steps, last_loss, demos, lengths, {}, history, timings)
    ckpt = run_dir / "actor.pt"
    _atomic_save(actor, ckpt, extra)
    _atomic_save(actor, cache_path(cfg), extra)

    # ---- final evaluation
    results: dict = {}
    t0 = time.perf_counter()
    if int(cfg.eval.final_episodes) > 0:
        for name in cfg.eval.final_scenes:
            env = _make_eval_env(cfg, actor, name)
            try:
                res = _evaluate(cfg, actor, env, int(cfg.eval.final_episodes), name)
            finally:
                env.close()
            results[name] = res
            log(res.metrics(f"eval/{name}/"), steps)
            print(res.table(max_scenes=10))
    timings["time/final_eval_s"] = time.perf_counter() - t0
    timings["time/periodic_eval_s"] = eval_time
    timings["time/total_s"] = time.perf_counter() - t_start
    log(timings, steps)

    # ---- checkpoint, with the final evaluation
    extra = _checkpoint_extra(cfg, horizon, steps, last_loss, demos, lengths, results, history, timings)
    _atomic_save(actor, ckpt, extra)
    _atomic_save(actor, cache_path(cfg), extra)
    actor.checkpoint_extra = extra  # as load_checkpoint sets it: callers see the same metadata either way
    if logger is not None and hasattr(logger, "log_hparams"):
        try:
            logger.log_hparams(cfg)
        except Exception:  # noqa: BLE001  (some backends reject nested hparams; not fatal)
            pass
    return actor, ckpt, results


def _checkpoint_extra(cfg, horizon, steps, last_loss, demos, lengths, results, history, timings) -> dict:
    """The SFT checkpoint's ``extra``: what the policy is for, how it was trained, its evaluation."""
    env_cfg = cfg.env
    return {
        "env_id": env_cfg.env_id,
        "control_mode": env_cfg.control_mode,
        "obs_mode": env_cfg.obs_mode,
        "sim_backend": env_cfg.sim_backend,
        "chunk_size": horizon,
        "max_episode_steps": int(env_cfg.max_episode_steps),
        "num_steps": int(cfg.policy.num_steps),
        "eval_fixed_scene_seed": int(cfg.eval.fixed_scene_seed),
        "cache_key": cache_key(cfg),
        "config": OmegaConf.to_container(cfg, resolve=True),
        "train_steps": steps,
        "final_loss_flow": last_loss,
        "demos": {
            "num_demos": demos.num_episodes,
            "seeds": list(demos.meta.get("seeds", [])),
            "episode_lengths": list(lengths),
            "num_steps": len(demos),
        },
        "eval": {name: r.to_dict() for name, r in results.items()},
        "eval_history": history,
        "timings": dict(timings),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def inherited_extra(actor) -> dict:
    """What a fine-tuned copy of an SFT actor keeps of its checkpoint's ``extra``.

    Everything (``env_id``, ``control_mode``, ``chunk_size``, demos, config, ...) but ``"eval"``:
    that is the SFT policy's own evaluation, which :func:`load_sft_checkpoint` would otherwise
    report for the fine-tuned policy.
    """
    return {k: v for k, v in getattr(actor, "checkpoint_extra", {}).items() if k != "eval"}


def load_sft_checkpoint(path: str | os.PathLike) -> tuple[Any, dict]:
    """Loads an SFT checkpoint: ``(actor, {scenes_name: EvalResult})`` (eval from its ``extra``)."""
    from torchrl_oes.evaluation import EvalResult
    from torchrl_oes.modules import FlowMatchingActor

    actor = FlowMatchingActor.load_checkpoint(path)
    actor.eval()
    evals = actor.checkpoint_extra.get("eval", {}) or {}
    return actor, {name: EvalResult.from_dict(d) for name, d in evals.items()}


def load_or_train_sft(
    cfg: Mapping | DictConfig | None = None,
    *,
    run_dir: str | os.PathLike | None = None,
    overwrite: bool = False,
) -> tuple[Any, Path, dict]:
    """The cached SFT checkpoint of ``cfg`` if there is one, else :func:`train_sft`.

    The cache is keyed by :func:`cache_key` (env, demos, policy and train sections). On a hit
    nothing is trained or evaluated: the returned evaluation is the one stored with the
    checkpoint (from the run that produced it, whatever the current ``eval`` section says); the
    returned actor's ``checkpoint_extra["eval_fixed_scene_seed"]`` is the current config's.
    ``cache.use=false`` always trains. ``overwrite``: as :func:`train_sft`'s, when it trains (a
    pipeline's own SFT folder, e.g. a recipe's ``<run_dir>/sft``, passes ``True``).

    Returns:
        ``(actor, checkpoint_path, eval_results)`` as :func:`train_sft`; on a hit the path is
        the cache path.
    """
    cfg = validate_config(cfg)
    path = cache_path(cfg)
    if cfg.cache.use and path.is_file():
        try:
            actor, results = load_sft_checkpoint(path)
        except Exception as err:  # noqa: BLE001  (corrupt / stale entry: retrain over it)
            warnings.warn(f"ignoring unreadable cached SFT checkpoint {path}: {err}", stacklevel=2)
        else:
            if actor.checkpoint_extra.get("cache_key") == cache_key(cfg):
                return _as_configured(actor, cfg), path, results
    return train_sft(cfg, run_dir=run_dir, overwrite=overwrite)


def _as_configured(actor, cfg):
    """A cached SFT actor as the current config names it: the entry may come from a run with
    another eval section, and the scene the caller (and the checkpoints it derives) calls "fixed"
    is the current config's."""
    actor.checkpoint_extra["eval_fixed_scene_seed"] = int(cfg.eval.fixed_scene_seed)
    return actor


def _sft_child(sft_yaml: str, run_dir: str | None, overwrite: bool = False) -> str:
    """:func:`load_sft_baseline`'s child process: loads or trains the baseline, returns its path."""
    _, path, _ = load_or_train_sft(OmegaConf.create(sft_yaml), run_dir=run_dir, overwrite=overwrite)
    return str(path)


def load_sft_baseline(
    cfg: Mapping | DictConfig | None = None,
    *,
    run_dir: str | os.PathLike | None = None,
    sim_backend: str = "cpu",
    isolate: bool | None = None,
    overwrite: bool = False,
) -> tuple[Any, Path, torch.device]:
    """:func:`load_or_train_sft` for a job whose rollouts run on ``sim_backend``.

    Returns ``(actor, checkpoint_path, device)`` with the actor on the sim's device (``cuda``
    for ``physx_cuda``). A missing GPU sim (no CUDA, no PhysX GPU library) fails first, before
    demos or training. The demos come from ManiSkill's CPU sim (motion planning, then a replay
    into the control mode), and SAPIEN has been reported to refuse GPU PhysX in a process that
    already used PhysX (haosulab/SAPIEN#157): with ``isolate`` (default: when the sim is
    ``physx_cuda``) the demos and the SFT
    baseline are made, or loaded, in a spawned child process and this one loads the checkpoint
    the child wrote. ``overwrite``: as :func:`train_sft`'s.
    """
    from torchrl_oes.envs.maniskill import _sim_device

    device = _sim_device(sim_backend)
    if isolate is None:
        isolate = device.type == "cuda"
    if isolate:
        import multiprocessing

        cfg = validate_config(cfg)
        with multiprocessing.get_context("spawn").Pool(1) as pool:
            path = Path(pool.apply(_sft_child, (
                OmegaConf.to_yaml(cfg, resolve=True), None if run_dir is None else str(run_dir), overwrite)))
        # the child's copy was adjusted in the child: this one is read from the file
        actor = _as_configured(load_sft_checkpoint(path)[0], cfg)
    else:
        actor, path, _ = load_or_train_sft(cfg, run_dir=run_dir, overwrite=overwrite)
    return actor.to(device), path, device
