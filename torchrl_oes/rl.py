"""Shared pieces of the RL baselines (``recipes/ppo_maniskill.py``, ``recipes/grpo_maniskill.py``).

The baselines fine-tune the *same* flow policy as Online-ES, from the same SFT checkpoint, on
the same chunked ManiSkill env stack, and are evaluated with the same function and seeds (the
ODE policy ``FlowMatchingActor`` with the fine-tuned weights and its latent z sampled, as Online-ES
is evaluated, against the frozen SFT baseline, with :func:`~torchrl_oes.evaluation.evaluate_policy`;
what they train is the SDE sampler around it, whose per-step noise the evaluation leaves out).
One difference in execution: Online-ES evaluates its chunks clipped to ``[-1, 1]`` (normalized), as its rollout env executes
``clip(τ + ε)``; the baselines evaluate them as they are trained, within the simulator's bounds
only, unless ``eval.clip_actions=true``. What differs otherwise is the update:
a likelihood for the flow policy (:class:`~torchrl_oes.modules.FlowSDEActor`) and TorchRL's
``ClipPPOLoss`` with GAE advantages (PPO) or group-normalized episode returns (GRPO).

Contents:

* config → objects: :func:`scenes_from_cfg`, :func:`make_sde_actor`, :func:`make_critic`,
  :func:`make_train_env`, :func:`make_optimizer`;
* GRPO data: :func:`group_scene_config` (``G`` envs / episodes reset to the same scene),
  :func:`valid_steps` (the steps of ``rollout(break_when_all_done=True)`` before padding),
  :func:`episode_returns`, :func:`group_normalized_advantages`;
* the bookkeeping every recipe shares: :class:`RunRecorder` (TorchRL logger, evaluation of the
  adapted and the baseline policy at the same points and seeds, the final before/after table,
  the success curve PNG, ``summary.json``).
"""
from __future__ import annotations

import copy
import json
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_oes.config_checks import check_bool, check_run_settings, scenes_from_cfg
from torchrl_oes.evaluation import check_eval_schedule, curve_point_due, curve_scheduled, plot_success_curve
from torchrl_oes.sft import inherited_extra

__all__ = [
    "RunRecorder",
    "budget_bar",
    "episode_returns",
    "group_ids_for_rollout",
    "group_normalized_advantages",
    "group_scene_config",
    "make_critic",
    "make_optimizer",
    "make_sde_actor",
    "make_train_env",
    "scenes_from_cfg",
    "valid_steps",
]


# --------------------------------------------------------------------------------------------- #
# config -> objects
# --------------------------------------------------------------------------------------------- #
def claim_run_dir(run_dir: Path, method: str, *, overwrite: bool = False) -> None:
    """Refuses a ``run_dir`` that holds a finished ``method`` run (``summary.json`` or its actor):
    a new run would overwrite its checkpoints and summary and append to its logs. ``overwrite``
    (a benchmark rerunning a variant into its own folder) removes the old summary instead."""
    earlier = [f for f in ("summary.json", f"{method.lower()}_actor.pt") if (Path(run_dir) / f).is_file()]
    if not earlier:
        return
    if not overwrite:
        held = method
        try:  # the run it holds may be another method's
            held = json.loads((Path(run_dir) / "summary.json").read_text()).get("method", method)
        except (OSError, ValueError, AttributeError):
            pass
        raise FileExistsError(
            f"run_dir {run_dir} already holds a {held} run ({', '.join(earlier)}); a new {method} run "
            "would overwrite its files and append to its logs. Choose another run_dir."
        )
    (Path(run_dir) / "summary.json").unlink(missing_ok=True)


def make_sde_actor(actor, sde_cfg: DictConfig):
    """:class:`~torchrl_oes.modules.FlowSDEActor` around ``actor`` from the ``sde`` config section."""
    from torchrl_oes.modules import FlowSDEActor

    sigma = sde_cfg.sigma
    sigma = list(sigma) if OmegaConf.is_list(sigma) else float(sigma)
    return FlowSDEActor(
        actor, sigma=sigma, learn_sigma=bool(sde_cfg.learn_sigma),
        sigma_bounds=(float(sde_cfg.sigma_min), float(sde_cfg.sigma_max)),
        include_prior=bool(sde_cfg.include_prior),
    )


class _Normalize(nn.Module):
    """``(obs - loc) / scale`` with fixed buffers (the SFT actor's observation statistics)."""

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("loc", loc.detach().clone())
        self.register_buffer("scale", scale.detach().clone())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs.to(self.loc.dtype) - self.loc) / self.scale


def make_critic(
    actor, *, hidden: int = 256, depth: int = 2, in_keys: Sequence[NestedKey] | None = None
):
    """A state-value MLP ``V(o)`` on the observation, normalized with the actor's statistics.

    A TorchRL :class:`~torchrl.modules.ValueOperator` (reads ``in_keys``, default the actor's,
    writes ``"state_value"`` ``[*B, 1]``); the last layer starts at zero so that ``V = 0`` at
    initialization (no spurious advantages from a random critic in the first iterations).
    """
    from torchrl.modules import MLP, ValueOperator

    if len(actor.obs_shape) != 1:
        raise ValueError("make_critic builds an MLP on flat observations; got obs shape "
                         f"{actor.obs_shape}.")
    mlp = MLP(in_features=actor.obs_shape[0], out_features=1, num_cells=[int(hidden)] * int(depth),
              activation_class=nn.Tanh)
    last = [m for m in mlp.modules() if isinstance(m, nn.Linear)][-1]
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    net = nn.Sequential(_Normalize(actor.obs_loc, actor.obs_scale), mlp)
    keys = list(in_keys or actor.in_keys)
    if len(keys) > 1:  # several observation entries, concatenated as the actor reads them
        net = _Concat(net)
    return ValueOperator(net, in_keys=keys)


class _Concat(nn.Module):
    """``net(cat(inputs, -1))``: the critic on several observation entries, as the actor reads them."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat(inputs, dim=-1))


def make_train_env(actor, sft_env_cfg: DictConfig, env_cfg: DictConfig, *, scenes, seed: int):
    """The training env: chunked ManiSkill env + ``ActionScaling``; episodes end at first success.

    ``env.reward_mode``: ``sparse`` (1 at success: the signal Online-ES gets), ``dense`` or
    ``normalized_dense`` (ManiSkill's shaped rewards, summed over the executed steps of a chunk).
    """
    from torchrl_oes.envs import make_maniskill_env
    from torchrl_oes.evaluation import add_action_scaling

    env = make_maniskill_env(
        sft_env_cfg.env_id, num_envs=int(env_cfg.num_envs), sim_backend=env_cfg.sim_backend,
        chunk_size=actor.chunk_size, parallel=bool(env_cfg.parallel), scenes=scenes,
        control_mode=sft_env_cfg.control_mode, max_episode_steps=int(env_cfg.max_episode_steps),
        reward_mode=str(env_cfg.reward_mode),
    )
    try:
        env = add_action_scaling(env, actor)
        env.set_seed(int(seed))
    except BaseException:  # a bad seed: the CPU workers must not outlive the error
        env.close(raise_if_closed=False)
        raise
    return env


def make_optimizer(actor_params, critic_params, cfg: DictConfig) -> torch.optim.Optimizer:
    """Adam with separate learning rates for the policy (``cfg.actor_lr``) and critic (``cfg.critic_lr``)."""
    groups = [{"params": [p for p in actor_params if p.requires_grad], "lr": float(cfg.actor_lr)}]
    critic_params = [p for p in critic_params if p.requires_grad]
    if critic_params:
        groups.append({"params": critic_params, "lr": float(cfg.critic_lr)})
    return torch.optim.Adam(groups)


# --------------------------------------------------------------------------------------------- #
# GRPO data
# --------------------------------------------------------------------------------------------- #
def group_scene_config(
    scenes: Mapping, group_size: int, *, num_groups: int, seed: int = 0
):
    """A scene schedule that resets ``group_size`` consecutive episodes to the same scene.

    The env's scene pool is each scene seed repeated ``group_size`` times, cycled
    (``SceneConfig(mode="pool", seeds=[s0]*G + [s1]*G + ..., order="cycle")``): with ``N`` env
    rows, row ``i``'s ``c``-th reset gets pool position ``p = i + c·N``, hence scene block
    ``p // G``, for every env kind (GPU batch, ``SerialEnv`` / ``ParallelEnv`` workers). So the
    ``G`` episodes of group ``g`` are those with ``(i + c·N) // G == g``, whatever order they
    finish in (:func:`group_ids_for_rollout`).

    * ``fixed``: one scene, every group on it;
    * ``pool``: the pool's scenes, block order shuffled once with ``seed`` (the pool is cycled);
    * ``random``: ``num_groups`` fresh scene seeds drawn with ``seed``.
    """
    from torchrl_oes.envs import SceneConfig

    group_size = int(group_size)
    if group_size < 1:
        raise ValueError(f"group_size must be >= 1, got {group_size}.")
    cfg = SceneConfig.from_any(dict(scenes))
    gen = torch.Generator().manual_seed(int(seed))
    if cfg.mode == "random":
        base = torch.randint(0, 2**31 - 1, (max(1, int(num_groups)),), generator=gen).tolist()
    elif cfg.mode == "pool":
        pool = cfg.pool
        base = [pool[i] for i in torch.randperm(len(pool), generator=gen).tolist()]
    else:
        base = cfg.pool
    return SceneConfig(mode="pool", seeds=[s for s in base for _ in range(group_size)], order="cycle")


def group_ids_for_rollout(num_rows: int, reset_index: int, group_size: int) -> torch.Tensor:
    """Group of each row's episode in the ``reset_index``-th full reset (see :func:`group_scene_config`)."""
    rows = torch.arange(int(num_rows))
    return (rows + int(reset_index) * int(num_rows)) // int(group_size)


def valid_steps(data: TensorDictBase, done_key: NestedKey = ("next", "done")) -> torch.Tensor:
    """Mask ``[N, T]`` of the steps up to and including each row's first ``done``.

    ``env.rollout(..., break_when_all_done=True)`` keeps stepping until every row is done and
    pads a finished row with copies of its last step; those copies are ``False`` here.
    """
    done = data.get(done_key).reshape(*data.shape[:2], -1).any(-1)
    done_before = torch.cumsum(done.long(), dim=1) - done.long()
    return done_before == 0


def episode_returns(
    data: TensorDictBase, valid: torch.Tensor, reward_key: NestedKey = ("next", "reward")
) -> torch.Tensor:
    """Undiscounted return of each row's episode, ``[N]`` (sum of rewards over valid steps)."""
    reward = data.get(reward_key).reshape(*data.shape[:2], -1).sum(-1)
    return (reward * valid.to(reward.dtype)).sum(1)


def group_normalized_advantages(
    returns: torch.Tensor, group_ids: torch.Tensor, *, eps: float = 1e-6
) -> torch.Tensor:
    """GRPO advantages ``(R - mean_g) / (std_g + eps)``, statistics within each group.

    The std is the population std (``unbiased=False``); a group whose returns are all equal
    (all successes or all failures) carries no preference and gets advantage 0.

    Examples:
        >>> group_normalized_advantages(torch.tensor([1., 0., 1., 1.]), torch.tensor([0, 0, 1, 1]))
        tensor([ 1.0000, -1.0000,  0.0000,  0.0000])
    """
    returns = returns.reshape(-1).to(torch.get_default_dtype())
    group_ids = group_ids.reshape(-1).to(returns.device)  # the returns' device (cuda on the GPU sim)
    if returns.shape != group_ids.shape:
        raise ValueError(
            f"returns {tuple(returns.shape)} and group_ids {tuple(group_ids.shape)} must match."
        )
    _, inverse, counts = torch.unique(group_ids, return_inverse=True, return_counts=True)
    num = counts.numel()
    sums = torch.zeros(num, dtype=returns.dtype, device=returns.device).index_add_(0, inverse, returns)
    mean = sums / counts
    centred = returns - mean[inverse]
    var = torch.zeros(num, dtype=returns.dtype, device=returns.device).index_add_(0, inverse, centred**2) / counts
    std = var.sqrt()[inverse]
    return torch.where(std > eps, centred / (std + eps), torch.zeros_like(centred))


# --------------------------------------------------------------------------------------------- #
# bookkeeping shared by the recipes
# --------------------------------------------------------------------------------------------- #
REWARD_MODES = ("sparse", "dense", "normalized_dense")


def validate_rl_common(cfg: DictConfig) -> None:
    """The checks the PPO and GRPO configs share: env reward / scenes, SDE noise, evaluation (the
    recipes call it first, before their own checks read ``env.num_envs``)."""
    name = "ppo" if "ppo" in cfg else "grpo"
    lrs = (f"{name}.actor_lr", f"{name}.critic_lr") if name == "ppo" else (f"{name}.actor_lr",)
    check_run_settings(cfg, seeds=(f"{name}.seed",), positives=lrs)
    env = cfg.env
    if env.reward_mode not in REWARD_MODES:
        raise ValueError(f"env.reward_mode must be one of {REWARD_MODES}, got {env.reward_mode!r}.")
    sde = cfg.sde
    sigma = sde.sigma
    values = list(sigma) if OmegaConf.is_list(sigma) else [sigma]
    if not all(0 < float(s) < float("inf") for s in values):
        raise ValueError(f"sde.sigma must be > 0 and finite, got {sigma!r}.")
    steps = int(cfg.sft.policy.num_steps)
    if len(values) not in (1, steps):
        raise ValueError(f"sde.sigma has {len(values)} values: give one, or one per denoising step "
                         f"(sft.policy.num_steps = {steps}).")
    if not 0 < float(sde.sigma_min) < float(sde.sigma_max):
        raise ValueError(f"sde.sigma_min / sigma_max must satisfy 0 < min < max, got "
                         f"{sde.sigma_min!r} / {sde.sigma_max!r}.")
    if sde.learn_sigma and not all(float(sde.sigma_min) <= float(s) <= float(sde.sigma_max) for s in values):
        raise ValueError(f"sde.learn_sigma: sde.sigma={sigma!r} lies outside [sigma_min, sigma_max] = "
                         f"[{sde.sigma_min}, {sde.sigma_max}] (it would be clamped).")
    if cfg.eval.policy not in ("ode", "sde"):
        raise ValueError(f"eval.policy must be ode or sde, got {cfg.eval.policy!r}.")
    if "clip_actions" in cfg.eval:  # absent: the default; null is refused
        check_bool(cfg, "eval.clip_actions")
    check_eval_schedule(cfg.eval)
    section = cfg.get(name, None)
    if section is not None:
        clip = section.get("grad_clip", None)
        if clip is not None and not float(clip) > 0:
            raise ValueError(f"{name}.grad_clip must be null or > 0, got {clip!r} (<= 0 would flip or "
                             "zero the gradient).")
        budget = section.get("max_chunks", None)
        if budget is not None and int(budget) < 1:
            raise ValueError(f"{name}.max_chunks must be null or >= 1, got {budget!r}.")
        target_kl = section.get("target_kl", None)
        if target_kl is not None and not float(target_kl) > 0:
            raise ValueError(f"{name}.target_kl must be null or > 0, got {target_kl!r} (<= 0 would stop every "
                             "iteration before its first step).")
        for key in ("entropy_coeff", "critic_coeff"):
            if key in section and float(section[key]) < 0:
                raise ValueError(f"{name}.{key} must be >= 0, got {section[key]!r}.")
        if "adv_eps" in section and not float(section.adv_eps) > 0:
            raise ValueError(f"{name}.adv_eps must be > 0, got {section.adv_eps!r}.")
        if "loss_critic_type" in section and section.loss_critic_type not in ("l1", "l2", "smooth_l1"):
            raise ValueError(f"{name}.loss_critic_type must be l1, l2 or smooth_l1, got {section.loss_critic_type!r}.")
        for key in ("critic_hidden", "critic_depth"):
            if key in section and int(section[key]) < 1:
                raise ValueError(f"{name}.{key} must be >= 1, got {section[key]!r}.")


def reseed_after_sft(seed: int, sft_path) -> None:
    """Puts torch's RNG where a cache hit of the SFT baseline leaves it: seeded with ``seed``, then
    the checkpoint's load (its module construction draws from the RNG).

    A cache miss trains the baseline in this process and reseeds torch with the SFT's own seed,
    so without this every training seed would draw the same critic and exploration noise then.
    On a hit it changes nothing: the state is the one the hit left.
    """
    from torchrl_oes.sft import load_sft_checkpoint

    torch.manual_seed(int(seed))
    load_sft_checkpoint(sft_path)


def clipped_policy_epochs(
    loss_fn, rb, optim, params, *, epochs: int, minibatches: int,
    grad_clip: float | None, target_kl: float | None,
) -> tuple[dict[str, float], int, float | None, bool]:
    """PPO-style epochs of ``ClipPPOLoss`` minibatch steps over a filled replay buffer.

    Each step sums the ``loss_*`` entries, clips the gradient norm (when ``grad_clip``) and steps
    ``optim``. The epochs stop early at the first minibatch whose approximate KL (of the current
    policy against the one that collected the data, measured before its step) passes
    ``target_kl``: that minibatch is not stepped on (as Stable-Baselines3's PPO), so the policy
    never moves further once it has drifted past the target. Its metrics are still averaged in.

    Returns:
        ``(mean metrics, optimizer steps, mean ratio of the first minibatch, stopped early)``.
    """
    metrics: dict[str, list[float]] = {}
    first_ratio, steps = None, 0

    def mean_metrics() -> dict[str, float]:
        return {k: sum(v) / len(v) for k, v in metrics.items()}

    for _ in range(int(epochs)):
        for _ in range(int(minibatches)):
            out = loss_fn(rb.sample())
            if first_ratio is None:
                first_ratio = float(out["mean_ratio"])
            for k, v in out.items():
                metrics.setdefault(k, []).append(float(v.detach().float().mean()))
            if target_kl is not None and float(out["kl_approx"]) > float(target_kl):
                return mean_metrics(), steps, first_ratio, True
            loss = sum(v for k, v in out.items() if k.startswith("loss_"))
            optim.zero_grad()
            loss.backward()
            if grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(params, float(grad_clip))
            optim.step()
            steps += 1
    return mean_metrics(), steps, first_ratio, False


def budget_bar(name: str, iterations: int, max_chunks: int | None, *, chunks_per_iteration: int | None = None,
               disable: bool = False):
    """The training progress bar: iterations, or collected chunks when a chunk budget ends the run.

    Returns ``(bar, advance)``; call ``advance(chunks)`` once per iteration with the chunks it
    collected. With ``max_chunks`` the bar's total is the budget (or ``iterations *
    chunks_per_iteration`` when that is smaller), so it ends full instead of at a few percent of
    ``iterations``.
    """
    from tqdm.auto import tqdm

    if max_chunks is None:
        bar = tqdm(total=int(iterations), desc=f"{name} iterations", disable=disable)
        return bar, lambda chunks: bar.update(1)
    total = int(max_chunks)
    if chunks_per_iteration is not None:
        total = min(total, int(iterations) * int(chunks_per_iteration))
    bar = tqdm(total=total, desc=f"{name} chunks", unit="chunk", disable=disable)
    return bar, lambda chunks: bar.update(min(int(chunks), bar.total - bar.n))


class RunRecorder:
    """Logger, evaluation schedule, final table, curve and summary of one fine-tuning run.

    Evaluates the fine-tuned policy ``policy`` and a frozen copy of it taken at construction
    (the SFT baseline, the no-update control) at the same seed, as ``torchrl_oes.online_es`` does,
    and times training separately from evaluation. Each evaluation gets a **fresh** evaluation
    env: on a reused ManiSkill CPU env the first episode after ``set_seed`` depends on what ran
    before (measured: the same policy and seed gave episode returns 47.36 then 53.50 in two
    consecutive calls on one env; a fresh env reproduces the first), so reusing one env would
    make the baseline's numbers depend on the adapted policy's evaluations.

    Args:
        cfg: the recipe config (reads ``logger``, ``eval``, ``env``, ``sft``).
        run_dir: output folder.
        policy: the policy to evaluate (the deterministic-ODE flow actor).
        method: the method's name in tables / plots (``"PPO"``, ``"GRPO"``).
    """

    def __init__(self, cfg: DictConfig, run_dir: Path, policy, *, method: str, eval_policy=None) -> None:
        from torchrl.record.loggers import get_logger

        from torchrl_oes.evaluation import make_policy_env

        self.cfg, self.run_dir, self.method = cfg, Path(run_dir), method
        self.policy = policy
        self.eval_policy = policy if eval_policy is None else eval_policy
        self.baseline = copy.deepcopy(self.eval_policy).eval()
        for p in self.baseline.parameters():
            p.requires_grad_(False)
        self.logger = None
        if cfg.logger.backend not in (None, "none", ""):
            self.logger = get_logger(cfg.logger.backend, logger_name=str(self.run_dir),
                                     experiment_name=cfg.logger.exp_name)
        ev, env_cfg, sft_env = cfg.eval, cfg.env, cfg.sft.env
        self.scenes = scenes_from_cfg(env_cfg)

        self.clip_actions = bool(ev.get("clip_actions", False))

        def make_eval_env():
            return make_policy_env(
                policy, sft_env.env_id, num_envs=int(ev.num_envs), scenes=self.scenes,
                control_mode=sft_env.control_mode, max_episode_steps=int(env_cfg.max_episode_steps),
                sim_backend=env_cfg.sim_backend, parallel=bool(env_cfg.parallel),
                clip_actions=(-1.0, 1.0) if self.clip_actions else None,
            )

        self.make_eval_env = make_eval_env
        self.curve: list[dict] = []
        self.stats: list[dict] = []
        self.final: dict = {}
        self.eval_time = 0.0  # all evaluation time
        self._eval_in_training = 0.0  # evaluation time after start_training (not training time)
        self.t_start = time.perf_counter()
        self.t_train, self._train_s = None, None  # _train_s: the clock frozen by stop_training
        self._keep = None  # (actor, sde_policy, sft_path) saved at each curve point (keep_policy_at_points)

    # -- logging
    def log(self, metrics: Mapping[str, float], step: int) -> None:
        if self.logger is not None:
            for name, value in metrics.items():
                self.logger.log_scalar(name, float(value), step=step)

    def _log_point(self, adapted, base, train_s: float, step: int) -> None:
        """A curve point's logger entries: both policies' evaluation and the clocks."""
        self.log({**adapted.metrics("eval/"), **base.metrics("eval_baseline/"), "time/train_s": train_s,
                  "time/eval_s": self.eval_time}, step)

    def record(self, row: dict, step: int, prefixed: Mapping[str, float]) -> None:
        """Keeps ``row`` in the summary's ``train_stats`` and logs ``prefixed`` metrics."""
        self.stats.append(row)
        self.log(prefixed, step)

    # -- evaluation
    def _evaluate(self, policy, episodes: int, label: str):
        from torchrl_oes.evaluation import evaluate_policy

        ev = self.cfg.eval
        # a factory: evaluate_policy builds the env, runs, and closes it
        return evaluate_policy(policy, self.make_eval_env, num_episodes=episodes, seed=int(ev.seed),
                               progress=bool(self.cfg.logger.progress), label=label)

    def start_training(self) -> None:
        self.t_train, self._train_s = time.perf_counter(), None

    def stop_training(self) -> None:
        """Freezes the training clock (call it before tearing the rollout env down: that is not
        training); :meth:`finish` reads the frozen value."""
        self._train_s = self.train_time()

    def train_time(self) -> float:
        if self._train_s is not None:
            return self._train_s
        if self.t_train is None:
            return 0.0
        return time.perf_counter() - self.t_train - self._eval_in_training

    def eval_point(self, update: int, *, chunks: int, episodes_run: int) -> dict:
        """Adapted and baseline at the same seed; a point of the curve (and logger entries)."""
        train_s = self.train_time()  # read before this point's evaluations run (they are not training)
        t0 = time.perf_counter()
        n = int(self.cfg.eval.episodes)
        adapted = self._evaluate(self.eval_policy, n, f"adapted@{update}")
        base = self._evaluate(self.baseline, n, f"baseline@{update}")
        elapsed = time.perf_counter() - t0
        self.eval_time += elapsed
        if self.t_train is not None:
            self._eval_in_training += elapsed
        point = {"update": update, "chunks": chunks, "episodes": episodes_run, "train_s": train_s,
                 "adapted": adapted.to_dict(episodes=False), "baseline": base.to_dict(episodes=False)}
        self._log_point(adapted, base, train_s, update)
        self.curve.append(point)
        return point

    def maybe_eval(self, update: int, *, chunks: int, episodes_run: int, last: bool = False) -> None:
        """Evaluates every ``eval.every`` updates, or each time ``chunks`` crosses a multiple of
        ``eval.every_chunks`` when that is set (the comparison's schedule in env steps).

        ``last``: the run ends after this iteration; with a final evaluation (``eval.final_episodes``)
        that is this point of the curve (more episodes), so no smaller one is run before it.
        """
        if last and int(self.cfg.eval.final_episodes):
            return
        if curve_point_due(self.curve, update=update, chunks=chunks, eval_cfg=self.cfg.eval):
            self.eval_point(update, chunks=chunks, episodes_run=episodes_run)
            if self._keep is not None:  # the policy of this point, so that a crash later loses no more
                self.save_actor(*self._keep)

    def keep_policy_at_points(self, actor, sde_policy, sft_path: Path) -> None:
        """Save the actor (:meth:`save_actor`) at every curve point during training, not only at the end."""
        self._keep = (actor, sde_policy, sft_path)

    # -- the end of the run
    def save_actor(self, actor, sde_policy, sft_path: Path) -> Path:
        """Saves the fine-tuned flow actor as ``run_dir/<method>_actor.pt``.

        A :meth:`FlowMatchingActor.save_checkpoint` file (so ``python -m torchrl_oes.evaluation
        --checkpoint`` and ``base_checkpoint=`` read it), whose ``extra`` keeps the SFT
        checkpoint's ``env_id`` / ``control_mode`` / ``chunk_size`` and adds the method's config
        (``<method>_config``), the SDE config, the learned exploration ``sigma``, the number of
        iterations, the SFT checkpoint's path and the training scenes (``train_scenes``).
        """
        key = self.method.lower()
        path = self.run_dir / f"{key}_actor.pt"
        tmp = path.with_name(f".{path.name}.tmp")  # written whole, then moved into place
        actor.save_checkpoint(tmp, extra={
            **inherited_extra(actor),
            f"{key}_config": OmegaConf.to_container(self.cfg[key], resolve=True),
            "sde_config": OmegaConf.to_container(self.cfg.sde, resolve=True),
            "sigma": sde_policy.sigma.detach().tolist(), f"{key}_iterations": len(self.stats),
            "sft_checkpoint": str(sft_path),
            # the horizon and sim it was trained with (the evaluation CLI's defaults)
            "max_episode_steps": int(self.cfg.env.max_episode_steps), "sim_backend": str(self.cfg.env.sim_backend),
            # the scenes it was trained on (the evaluation CLI's defaults for --scenes fixed / pool)
            "train_scenes": dict(self.scenes),
            **({"eval_fixed_scene_seed": int(self.scenes["seed"])} if self.scenes["mode"] == "fixed" else {}),
        })
        os.replace(tmp, path)
        return path

    @property
    def curve_scheduled(self) -> bool:
        """Whether the run has a curve (:func:`torchrl_oes.evaluation.curve_scheduled`)."""
        return curve_scheduled(self.cfg.eval)

    def finish(self, *, updates: int, chunks: int, episodes_run: int, checkpoint: Path,
               sft_path: Path, extra: Mapping[str, Any] | None = None) -> dict:
        train_s = self.train_time()
        self.t_train = None
        t0 = time.perf_counter()
        ev = self.cfg.eval
        n = int(ev.final_episodes)
        if n:
            self.final["baseline"] = self._evaluate(self.baseline, n, "baseline (SFT, no updates)")
            self.final["adapted"] = self._evaluate(self.eval_policy, n, f"{self.method} ({updates} updates)")
        self.eval_time += time.perf_counter() - t0
        if self.curve_scheduled and (not self.curve or self.curve[-1]["update"] != updates) and self.final:
            self.curve.append({"update": updates, "chunks": chunks, "episodes": episodes_run,
                               "train_s": train_s,
                               **{k: v.to_dict(episodes=False) for k, v in self.final.items()}})
            # the logger's last point of the curve, as Online-ES logs its final evaluation
            self._log_point(self.final["adapted"], self.final["baseline"], train_s, updates)
        sft_env = self.cfg.sft.env
        lines = [f"{self.method} on {sft_env.env_id} ({sft_env.control_mode}), scenes={self.scenes}, "
                 f"{updates} updates, {episodes_run} training episodes, {chunks} chunks",
                 f"{'policy':34s}{'n':>6s}{'success_once':>14s}{'95% CI':>18s}{'success_at_end':>16s}"]
        for res in self.final.values():
            lo, hi = res.success_once_ci
            lines.append(f"{res.label:34s}{res.num_episodes:6d}{res.success_once:14.3f}"
                         f"{f'[{lo:.3f}, {hi:.3f}]':>18s}{res.success_at_end:16.3f}")
        table = "\n".join(lines)
        plot = None
        if self.curve:
            plot = str(plot_success_curve(self.curve, self.run_dir / "success_curve.png",
                             f"{self.method}, {sft_env.env_id}, {self.scenes['mode']} scene",
                             self.method, x="chunks"))
        summary = {
            "method": self.method, "env_id": sft_env.env_id, "control_mode": sft_env.control_mode,
            "scenes": self.scenes, "updates": updates, "episodes": episodes_run, "chunks": chunks,
            "final": {k: v.to_dict(episodes=False) for k, v in self.final.items()},
            "curve": self.curve, "train_stats": self.stats, "table": table, "plot": plot,
            "time": {"train_s": train_s, "eval_s": self.eval_time,
                     "total_s": time.perf_counter() - self.t_start},
            "eval_clip_actions": self.clip_actions,
            "checkpoint": str(checkpoint), "sft_checkpoint": str(sft_path), **dict(extra or {}),
        }
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
        return summary
