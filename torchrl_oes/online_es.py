"""The Online-ES training loop used by ``recipes/oes_maniskill.py`` (and the comparison benchmark).

:func:`run_online_es` wires the TorchRL pieces together:

1. the SFT baseline (:func:`torchrl_oes.sft.load_or_train_sft`, cached) and a frozen copy of it as
   the no-update control;
2. a chunked ManiSkill env (:func:`~torchrl_oes.envs.make_maniskill_env`) +
   ``ActionScaling`` (normalized chunk -> env units) + :class:`TrajectoryPerturbation` (τ̂ = τ + ε);
3. a TorchRL :class:`~torchrl.collectors.Collector` over it with the flow actor;
4. a ``ReplayBuffer`` with :class:`~torchrl_oes.data.SuccessRatioSampler` (Ω: whole, fresh
   trajectories, ``|S| > 2|F|``) and :class:`~torchrl_oes.objectives.OnlineESLoss`;
5. one optimizer step per Ω, evaluation of adapted and baseline at the same points and seeds,
   a final before/after evaluation, a table, a PNG curve and TorchRL logger output.
"""
from __future__ import annotations

import copy
import json
import os
import time
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict

from torchrl_oes.config_checks import check_bool, check_int, check_run_settings, is_int, require_int, scenes_from_cfg

__all__ = ["BEST_ACTOR_FILE", "STATE_FILE", "JudgeWindow", "PlateauRestart", "SuccessStepCheck", "replay_storage_size", "resume_mismatches", "run_online_es", "validate_oes_config"]

#: the training state :func:`run_online_es` writes to its run dir after every
#: ``oes.checkpoint_every`` updates, and reads back with ``oes.resume``
STATE_FILE = "oes_state.pt"
#: ``oes.keep_best``: the policy with the highest online success of the run (the SFT baseline
#: included), judged on the Omega it filled
BEST_ACTOR_FILE = "oes_actor_best.pt"
STATE_FORMAT = 1

# what a resumed run may change: how long it runs, how many envs collect, how it is evaluated
# and logged, which actor checkpoints it keeps, the lr (not under the cosine or step schedules:
# resume_mismatches) and the feedback baseline. Everything else (the method, the scenes, the eval seed, the SFT baseline)
# must match.
_FREE_ON_RESUME = (
    "oes.num_updates", "oes.max_chunks", "oes.max_episodes_without_fill", "oes.resume", "oes.resume_optimizer", "oes.lr",
    "oes.feedback_baseline",  # a second stage may center J (the steps' rule, like the lr)
    "oes.judge_window",  # which episodes judge the next policies (a resumed run starts new episodes anyway)
    "oes.actor_checkpoints", "oes.keep_best",
    "oes.checkpoint_every", "oes.step_check.final", "env.num_envs", "env.parallel", "eval.every", "eval.every_chunks", "eval.episodes",
    "eval.final_episodes", "eval.num_envs", "eval.baseline", "eval.reuse_baseline", "eval.clip_actions", "logger",
    "run_dir", "sft",  # the SFT baseline is compared through its cache key and weights instead
)
# settings added after STATE_FORMAT 1 was written: a state that lacks one was trained with this value
_ADDED_DEFAULTS = {"oes.step_check.z": None, "oes.step_check.shrink": 0.5, "oes.step_check.max_retries": 2,
                   "oes.in_flight_only": False, "oes.step_check.reference": "last", "oes.success": "once", "eval.clip_actions": False,
                   "oes.lr_milestones": [], "oes.lr_gamma": 0.3, "oes.lr_patience": 3, "oes.lr_restore_best": True,
                   "oes.feedback_baseline": None, "oes.sigma_steps": None,
                   "oes.judge_window": "finished", "eval.every_chunks": None, "base_checkpoint": None}


# Every result measured before 2026-12-16 evaluated the chunks unclipped (only the simulator's
# bounds); the recipe now evaluates them as the rollout env executes them (eval.clip_actions=true).
# The pinned settings below were measured unclipped and carry this override.
UNCLIPPED_EVAL_OVERRIDES = ("eval.clip_actions=false",)
# The small-|Omega| setting of the ablations, the comparison and the first measurements (the
# recipe's default before 2026-12-13): |Omega| = 10, sigma = 0.05, Adam 1e-6, 60 updates,
# regression onto the executed chunk, no step check. Benchmarks that reproduce those tables pin
# it; the recipe's default is now the large-|Omega| setting (see recipes/config/oes_maniskill.yaml).
SMALL_OMEGA_OVERRIDES = (
    "oes.omega_size=10", "oes.num_updates=60", "oes.sigma=0.05", "oes.lr=1e-6",
    "oes.target=executed", "oes.max_episodes_without_fill=500", "eval.every=20",
    "oes.step_check.z=null", *UNCLIPPED_EVAL_OVERRIDES,
)
# The recipe's default from 2026-12-13 to 2026-12-14 (|Omega| = 400, Adam 1e-5, no step check):
# the results measured with it (docs/experiments.md) name these overrides on top of today's default.
ADAM_1E5_OVERRIDES = ("oes.lr=1e-5", "oes.step_check.z=null", *UNCLIPPED_EVAL_OVERRIDES)
LR_SCHEDULES = ("constant", "cosine", "failure_rate", "step", "plateau")  # oes.lr_schedule


def _update_counts(value) -> bool:
    """Whether ``value`` is a list of update counts (ints >= 1): oes.actor_checkpoints, oes.lr_milestones."""
    return isinstance(value, (list, ListConfig)) and all(is_int(u, 1) for u in value)


def validate_oes_config(cfg: DictConfig) -> None:
    """Checks the `oes` / `env` / `eval` sections; one clear error before any work starts."""
    oes = cfg.oes
    if cfg.get("tasks"):
        raise ValueError(f"tasks={list(cfg.tasks)} is a multi-task config: run it with "
                         "run_online_es_tasks (the recipe does), not run_online_es.")
    check_run_settings(cfg, seeds=("oes.seed",), positives=("oes.lr", "oes.sigma"))
    base = cfg.get("base_checkpoint", None)
    if base is not None and not Path(str(base)).expanduser().is_file():
        raise FileNotFoundError(f"base_checkpoint: no such file: {base}")
    check_int(cfg, "oes.num_updates", 1)
    check_int(cfg, "oes.omega_size", 1)
    if oes.get("max_chunks", None) is not None and not is_int(oes.max_chunks, 1):
        raise ValueError(f"oes.max_chunks must be null or an int >= 1, got {oes.max_chunks!r}.")
    if oes.sigma_end is not None and not float(oes.sigma_end) > 0:
        raise ValueError(f"oes.sigma_end must be > 0 or null, got {oes.sigma_end!r}.")
    sigma_steps = oes.get("sigma_steps", None)
    if sigma_steps is not None:
        if oes.sigma_end is not None:
            raise ValueError("oes.sigma_steps and oes.sigma_end are two sigma schedules: set one of them "
                             f"(got sigma_steps={list(sigma_steps)!r}, sigma_end={oes.sigma_end!r}).")
        if isinstance(sigma_steps, (str, int, float)) or not len(sigma_steps) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < float("inf") for v in sigma_steps):
            raise ValueError("oes.sigma_steps must be null or a non-empty list of sigmas > 0 (updates 2, 3, ... "
                             f"after oes.sigma; the last is held), got {sigma_steps!r}.")
    if oes.feedback not in ("failure_aware", "success_only"):
        raise ValueError(f"oes.feedback must be failure_aware or success_only, got {oes.feedback!r}.")
    if oes.get("feedback_baseline", None) not in (None, "none", "mean"):
        raise ValueError(f"oes.feedback_baseline must be null, none or mean, got {oes.feedback_baseline!r}.")
    if oes.get("success", "once") not in ("once", "at_end"):
        raise ValueError(f"oes.success must be once (J from the first success; episodes end there) or "
                         f"at_end (J from the state at the horizon), got {oes.success!r}.")
    if oes.get("control", None) not in (None, "random_outcome"):
        raise ValueError(f"oes.control must be null or random_outcome, got {oes.control!r}.")
    if oes.optimizer not in ("adam", "sgd"):
        raise ValueError(f"oes.optimizer must be adam or sgd, got {oes.optimizer!r}.")
    if oes.get("target", "executed") not in ("executed", "perturbed"):
        raise ValueError(f"oes.target must be executed or perturbed, got {oes.target!r}.")
    if oes.get("lr_schedule", "constant") not in LR_SCHEDULES:
        raise ValueError(f"oes.lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {oes.lr_schedule!r}.")
    if not isinstance(oes.get("keep_best", False), bool):
        raise ValueError(f"oes.keep_best must be true or false, got {oes.get('keep_best')!r}.")
    if oes.get("judge_window", "finished") not in JUDGE_WINDOWS:
        raise ValueError(f"oes.judge_window must be one of {', '.join(JUDGE_WINDOWS)}, got {oes.get('judge_window')!r}.")
    if not isinstance(oes.get("in_flight_only", False), bool):
        raise ValueError(f"oes.in_flight_only must be true or false, got {oes.get('in_flight_only')!r}.")
    if not _update_counts(oes.get("actor_checkpoints") or []):
        raise ValueError(f"oes.actor_checkpoints must be a list of update counts >= 1, got {oes.get('actor_checkpoints')!r}.")
    if oes.get("lr_schedule", "constant") == "step":
        milestones = oes.get("lr_milestones") or []
        if not milestones or not _update_counts(milestones) or list(milestones) != sorted(set(milestones)):
            raise ValueError("oes.lr_schedule=step needs oes.lr_milestones, increasing update counts >= 1 "
                             f"after which the lr is multiplied by oes.lr_gamma, got {oes.get('lr_milestones')!r}.")
    if oes.get("lr_schedule", "constant") in ("step", "plateau"):
        if not 0 < float(oes.get("lr_gamma", 0.3)) <= 1:
            raise ValueError(f"oes.lr_gamma must be in (0, 1], got {oes.get('lr_gamma')!r}.")
    if oes.get("lr_schedule", "constant") == "plateau":
        PlateauRestart.check_settings(patience=oes.get("lr_patience", 3), gamma=oes.get("lr_gamma", 0.3),
                                      restore=oes.get("lr_restore_best", True), prefix="oes.",
                                      names=("lr_patience", "lr_gamma", "lr_restore_best"))
    if oes.mirrored and cfg.env.num_envs % 2:
        raise ValueError(
            f"env.num_envs={cfg.env.num_envs} must be >= 1 (and even with oes.mirrored=true)."
        )
    if oes.mirrored and cfg.env.scenes.mode != "fixed":
        raise ValueError(
            "oes.mirrored=true needs env.scenes.mode=fixed: a mirrored pair must share its scene, "
            "and the per-worker scene draws of pools / random scenes are not paired yet."
        )
    if "clip_actions" in cfg.eval:  # absent: the default; null is refused
        check_bool(cfg, "eval.clip_actions")
    from torchrl_oes.evaluation import check_eval_schedule

    check_eval_schedule(cfg.eval)
    resume = oes.get("resume", False)
    if resume not in (False, True, "auto"):
        raise ValueError(f"oes.resume must be false, true or auto, got {resume!r}.")
    if oes.get("resume_optimizer", True) not in (False, True):
        raise ValueError(f"oes.resume_optimizer must be true or false, got {oes.resume_optimizer!r}.")
    if (oes.get("lr_schedule", "constant") == "plateau" and oes.get("lr_restore_best", True)
            and oes.max_staleness is None):
        raise ValueError("oes.lr_schedule=plateau with oes.lr_restore_best=true needs a bounded "
                         "oes.max_staleness: the episodes of the abandoned policy are discarded as stale "
                         "when the weights go back to the best policy's.")
    check = _step_check_settings(oes)
    if check is not None:
        SuccessStepCheck.check_settings(**check, prefix="oes.step_check.")
        if oes.max_staleness is None:
            raise ValueError("oes.step_check needs a bounded oes.max_staleness: the episodes of a "
                             "rejected step are discarded as stale.")
        final = oes.step_check.get("final", False)
        if not isinstance(final, bool):
            raise ValueError(f"oes.step_check.final must be true or false, got {final!r}.")
    elif oes.get("step_check", None) and oes.step_check.get("final", False):
        raise ValueError("oes.step_check.final=true judges the last step with the step check, which is "
                         "off (oes.step_check.z=null): set a z or drop final.")
    every = oes.get("checkpoint_every", 1)
    if not (isinstance(every, int) and every >= 0):
        raise ValueError(f"oes.checkpoint_every must be an int >= 0 (0: never), got {every!r}.")
    clip = oes.get("grad_clip", None)
    if clip is not None and not float(clip) > 0:
        raise ValueError(f"oes.grad_clip must be > 0 or null (no clipping), got {clip!r}.")
    # the perturbation's and the sampler's own checks (noise, smoothing, the sigma anneal, the
    # S:F ratio, the fill limit), here rather than after the demos and the SFT step
    for what, build in (("perturbation", _make_perturbation), ("sampler", _make_sampler)):
        try:
            built = build(cfg)
            if what == "perturbation" and oes.smoothing is not None:
                built.projection(_chunk_size(cfg))  # the refit's degree / knots against H
        except (ValueError, TypeError) as err:
            raise ValueError(f"oes: invalid {what} settings: {err}") from None


def _chunk_size(cfg: DictConfig) -> int:
    """H of the policy the run adapts: the base checkpoint's, else the SFT config's."""
    base = cfg.get("base_checkpoint", None)
    if base is not None:
        try:
            saved = torch.load(Path(str(base)).expanduser(), map_location="cpu", weights_only=True)
            return int(saved["config"]["chunk_size"])
        except Exception as err:  # noqa: BLE001  (one message for an unreadable / foreign file)
            raise ValueError(f"base_checkpoint {base}: cannot read its chunk size ({err!r})") from None
    return int(cfg.sft.policy.chunk_size)


def feedback_success_key(oes: DictConfig) -> tuple[str, str]:
    """The key of the rollout data that decides an episode's J (read at its last step).

    ``oes.success=once``: ``("next", "success")`` (episodes end at the first success), or
    ``("next", "success_once")`` with ``oes.mirrored`` (pairs run to the horizon in lock step);
    ``oes.success=at_end``: ``("next", "success_at_end")`` (the task solved when the horizon ends:
    J then rewards holding the goal, not only reaching it).
    """
    if oes.get("success", "once") == "at_end":
        return ("next", "success_at_end")
    return ("next", "success_once") if oes.mirrored else ("next", "success")


def randomize_outcomes(data, success_key, done: torch.Tensor, rate: float, *, generator=None) -> None:
    """The ``oes.control=random_outcome`` relabeling, in place: outcome-blind feedback.

    Every finished episode's outcome (``success_key`` where ``done``) becomes a coin flip with
    probability ``rate`` (the running success rate), so the sampler still fills Omega with the same
    S:F make-up but J carries no information about the chunk that was executed: a run with it
    measures what the update does without the ES signal. Unfinished steps are left as they are.
    """
    success = data[success_key]
    coin = (torch.rand(success.shape, generator=generator) < float(rate)).to(success.device)
    data.set(success_key, torch.where(done.reshape(success.shape), coin, success))


JUDGE_WINDOWS = ("finished", "cohort")  # oes.judge_window


class JudgeWindow:
    """The finished episodes that measure the current policy, for the step check and its kin.

    :class:`SuccessStepCheck`, :class:`PlateauRestart`, ``oes.keep_best`` and the failure-rate lr
    judge a policy by the online success of episodes it ran. Two rules:

    - ``"finished"`` (default; every run recorded so far): every episode finished since the last
      :meth:`take`. Those in flight at the last weight change ran partly with the old weights:
      with 2 rollout envs at most 2 of the ~430 episodes an update of the default judges, with
      ``N`` batched envs on the GPU sim up to ``N``.
    - ``"cohort"``: the episodes begun after the last weight change, up to the moment the window
      closes (the first :meth:`judgeable` call that finds one of them finished), each counted when
      it finishes; the policy can be judged once all of them have finished. The cohort is fixed by
      start time, so its expected counts do not depend on the episodes' lengths (a cohort of a few
      episodes has the small-sample bias of any ratio). Counting only the
      episodes begun after the change and finished by the time Ω fills is not: when Ω fills
      within a horizon (a GPU batch), those are the short ones, and episodes end at their first
      success. The price is a wait of up to one horizon before each judgement.

    Feed it every collected batch (:meth:`observe`, before any control alters the outcomes), call
    :meth:`policy_changed` whenever the collector's weights change, and when Ω could be sampled,
    judge only if ``pending[0] > 0`` and :meth:`judgeable`, then :meth:`take` the counts.
    Trajectories are told apart by ``traj_key`` (TorchRL's ``("collector", "traj_ids")``); the
    rows of one trajectory must come in time order (any flattening of a collector batch keeps
    it), and each batch must have been collected with one set of weights (a synchronous
    :class:`~torchrl.collectors.Collector`).

    Args:
        rule (str): ``"finished"`` or ``"cohort"``.

    Keyword Args:
        done_key, success_key, traj_key (NestedKey): where the batch keeps them. Default to
            ``("next", "done")``, ``("next", "success")``, ``("collector", "traj_ids")``.

    Examples:
        >>> window = JudgeWindow("cohort")
        >>> for batch in collector:
        ...     window.observe(batch.reshape(-1))
        ...     rb.extend(batch.reshape(-1))
        ...     if window.pending[0] > 0 and rb.can_sample() and window.judgeable():
        ...         episodes, successes = window.take()
        ...         verdict = check.judge(successes, episodes)
        ...         ...                          # the optimizer step, or a backtrack
        ...         window.policy_changed(); collector.update_policy_weights_()
    """

    def __init__(self, rule: str = "finished", *, done_key=("next", "done"), success_key=("next", "success"),
                 traj_key=("collector", "traj_ids")) -> None:
        if rule not in JUDGE_WINDOWS:
            raise ValueError(f"JudgeWindow: rule must be one of {', '.join(JUDGE_WINDOWS)}, got {rule!r}.")
        self.rule = rule
        self.done_key, self.success_key, self.traj_key = done_key, success_key, traj_key
        self._tag = 0  # what a trajectory starting now is tagged with
        self._cohort = 0  # the tag of the cohort being judged (rule="cohort")
        self._starts: dict[int, int] = {}  # running trajectory -> its tag
        self._running = 0  # running trajectories of the cohort
        self.closed = False  # the cohort takes no new trajectories
        self._episodes = self._successes = 0  # counted since the last take
        self.num_left_out = 0  # finished episodes not counted (rule="cohort"): in flight at a change, or begun after the close
        self.num_changes = 0  # policy_changed calls: which weights the collector runs

    @property
    def pending(self) -> tuple[int, int]:
        """``(episodes, successes)`` counted since the last :meth:`take`."""
        return self._episodes, self._successes

    def observe(self, batch) -> None:
        """Counts the episodes that finish in ``batch`` (one row per chunk, a flat batch)."""
        missing = [k for k in (self.done_key, self.success_key, self.traj_key) if k not in batch.keys(True)]
        if missing:
            raise KeyError(f"JudgeWindow.observe: the batch has no {missing} (keys: {list(batch.keys(True, True))}).")
        done = batch.get(self.done_key).reshape(-1).tolist()
        success = batch.get(self.success_key).reshape(-1).tolist()
        traj = batch.get(self.traj_key).reshape(-1).tolist()
        if not len(done) == len(success) == len(traj):
            raise ValueError(f"JudgeWindow.observe: {len(done)} done, {len(success)} success and {len(traj)} "
                             "trajectory entries: one of each per row expected.")
        for d, ok, tid in zip(done, success, traj):
            if tid not in self._starts:
                self._starts[tid] = self._tag
                self._running += self._tag == self._cohort
            if not d:
                continue
            tag = self._starts.pop(tid)
            if tag == self._cohort:
                self._running -= 1
            if self.rule == "finished" or tag == self._cohort:
                self._episodes += 1
                self._successes += int(bool(ok))
            else:
                self.num_left_out += 1

    def judgeable(self) -> bool:
        """Whether the current policy can be judged now (call it when Ω could be sampled).

        ``"finished"``: always. ``"cohort"``: the first call with one of the cohort's episodes
        finished closes the cohort (episodes begun from now on are not in it); true once every
        episode of the cohort has finished."""
        if self.rule == "finished":
            return True
        if self._episodes == 0:
            return False  # nothing finished yet: the cohort stays open
        if not self.closed:
            self.closed = True
            self._tag += 1
        return self._running == 0

    def policy_changed(self) -> None:
        """The collector's weights changed: the episodes running now are not the new policy's."""
        self._tag += 1
        self._cohort, self._running, self.closed = self._tag, 0, False
        self.num_changes += 1

    def take(self) -> tuple[int, int]:
        """``(episodes, successes)`` counted since the last call; the count starts again.

        Under ``"cohort"`` the next cohort opens at once with the same weights: the episodes
        begun from now on (those begun since the close, some of them already counted out, are
        left out). So a judgement that no weight change follows (the run's last, a user loop's)
        does not leave the window closed."""
        counts = self.pending
        self._episodes = self._successes = 0
        if self.rule == "cohort" and self.closed:
            self._tag += 1
            self._cohort, self._running, self.closed = self._tag, 0, False
        return counts

    def state_dict(self) -> dict:
        # running trajectories are not saved: a resumed run starts new episodes with new envs
        return {"rule": self.rule, "pending": list(self.pending), "num_left_out": self.num_left_out,
                "closed": self.closed, "running": self._running, "num_changes": self.num_changes}

    def load_state_dict(self, state: dict) -> None:
        """Restores the counts. The episodes that were running are gone with their envs: a cohort
        that still had some running is dropped (its finished part would favour the short
        episodes) and a new one opens; a closed cohort whose episodes had all finished is judged."""
        self._episodes, self._successes = (int(v) for v in state["pending"])
        self.num_left_out = int(state.get("num_left_out", 0))
        self.num_changes = int(state.get("num_changes", 0))
        self._starts, self._running = {}, 0
        self.closed = bool(state.get("closed", False))
        if self.rule == "cohort" and int(state.get("running", 0)) > 0:
            self.num_left_out += self._episodes  # counted out, as the running ones were lost
            self._episodes = self._successes = 0
            self.closed = False
        if self.closed and self._episodes == 0:
            self.closed = False  # nothing to judge (a state saved after a take): a new cohort opens
        self._cohort = self._tag
        if self.closed:
            self._tag = self._cohort + 1  # new episodes are not the closed cohort's


class SuccessStepCheck:
    """Backtracking on the online success rate: a step that makes the policy worse is shrunk.

    Online-ES's updates are one optimizer step per Ω; with a large step (Adam moves every weight
    by about ``lr`` per update, whatever the gradient's size) one Ω that points the wrong way can
    undo what earlier updates gained (docs/experiments.md, "A larger step"). The episodes that fill the next Ω
    measure the stepped policy anyway, so this check costs no extra episodes: it compares their
    online (perturbed) success rate ``p`` with the rate ``p0`` of the episodes the step was
    computed from, and rejects the step when ``p < p0 - z · se`` (``se`` the standard error of
    the difference of the two rates). A rejected step is retried at ``shrink`` times its length
    along the same direction, ``θ = θ0 + shrink^k · Δ``; when the last of ``max_retries`` such
    retries is rejected too (``max_retries + 1`` rejections in a row) the parameters go back to ``θ0`` and the next measurement is accepted as it is (a fresh
    rate for ``θ0``, and a new step from fresh data). The episodes of a rejected policy must not
    reach the loss: the loop discards them (:meth:`SuccessRatioSampler.discard_stored`).

    ``reference="last"`` compares with the last accepted point; ``"best"`` with the best rate
    accepted so far (reset by a revert), which also catches a decline spread over several steps
    each within the noise (training seed 4 at Adam 1e-4: 0.753 → 0.708 → 0.654, 1.5 and 1.8
    standard errors per step, 3.3 from the best; there the policy still ended no better than
    with ``"last"``, docs/experiments.md, "Training seeds and the step check").

    The optimizer's state (Adam's moments, the lr schedule) is left as it is: a rejection
    changes where the parameters are, not the gradient history. The check reads real outcomes,
    so under ``oes.control=random_outcome`` it still selects on them (a random-search control).

    Args:
        params (iterable of tensors): the parameters the optimizer steps.
        z (float): rejection threshold in standard errors (``2.0``: a one-sided ~2% false
            rejection rate when nothing changed, for independent episodes; the standard error
            treats every episode as one draw, so with ``oes.mirrored`` pairs, whose two outcomes
            are correlated, it is too small and false rejections are more frequent than that).
        shrink (float): the factor a rejected step's length is multiplied by, in (0, 1).
        max_retries (int): shrunk retries before going back to ``θ0``.
        reference (str): what a new rate is compared with: ``"last"`` (the last accepted point,
            default) or ``"best"`` (the best accepted rate since the last revert).

    Examples:
        >>> check = SuccessStepCheck(actor.parameters(), z=2.0)
        >>> verdict = check.judge(successes, episodes)   # episodes of the current policy
        >>> if verdict == "accept":
        ...     check.before_step(); optim.step(); check.after_step()
        ... else:
        ...     sampler.discard_stored()                   # its episodes must not be used
    """

    def __init__(self, params, *, z: float = 2.0, shrink: float = 0.5, max_retries: int = 2,
                 reference: str = "last") -> None:
        self.params = [p for p in params]
        if not self.params:
            raise ValueError("SuccessStepCheck: no parameters to check.")
        self.check_settings(z=z, shrink=shrink, max_retries=max_retries, reference=reference)
        self.z, self.shrink, self.max_retries = float(z), float(shrink), int(max_retries)
        self.reference = reference
        self._origin: list[torch.Tensor] | None = None  # θ0, the last accepted point
        self._delta: list[torch.Tensor] | None = None  # the step taken from θ0
        self._reference: tuple[int, int] | None = None  # (successes, episodes) measured at θ0
        self.scale = 1.0  # the fraction of the step the parameters now sit at
        self.retries = 0
        self.num_rejected = 0

    @staticmethod
    def check_settings(*, z, shrink, max_retries, reference, prefix: str = "SuccessStepCheck: ") -> None:
        """One clear error for a bad setting (``prefix`` names where it came from)."""
        if not float(z) >= 0:
            raise ValueError(f"{prefix}z must be >= 0, got {z!r}.")
        if not 0.0 < float(shrink) < 1.0:
            raise ValueError(f"{prefix}shrink must be in (0, 1), got {shrink!r}.")
        if not is_int(max_retries, 0):
            raise ValueError(f"{prefix}max_retries must be an int >= 0, got {max_retries!r}.")
        if reference not in ("last", "best"):
            raise ValueError(f"{prefix}reference must be last or best, got {reference!r}.")

    @staticmethod
    def rejects(p0: float, n0: int, p: float, n: int, z: float) -> bool:
        """Whether rate ``p`` (``n`` episodes) is below ``p0`` (``n0``) by more than ``z`` std errors."""
        se = (p0 * (1 - p0) / max(n0, 1) + p * (1 - p) / max(n, 1)) ** 0.5
        return p < p0 - z * se

    def judge(self, successes: int, episodes: int) -> str:
        """Judges the current parameters from ``successes`` of ``episodes`` run with them.

        Returns ``"accept"`` (they become the new ``θ0``; take the next step from here),
        ``"backtrack"`` (the parameters were moved to a shorter step) or ``"revert"`` (they were
        moved back to ``θ0``). After anything but ``"accept"`` the caller must discard the
        episodes, collect new ones and judge again.
        """
        successes, episodes = int(successes), int(episodes)
        if episodes < 1 or not 0 <= successes <= episodes:
            raise ValueError(f"SuccessStepCheck.judge: {successes} successes of {episodes} episodes.")
        tested = self._reference is not None and self._delta is not None and self.scale > 0
        if tested:
            s0, n0 = self._reference
            if self.rejects(s0 / n0, n0, successes / episodes, episodes, self.z):
                self.num_rejected += 1
                self.retries += 1
                self.scale = self.shrink * self.scale if self.retries <= self.max_retries else 0.0
                self._place()
                return "backtrack" if self.scale > 0 else "revert"
        s0, n0 = self._reference if self._reference is not None else (0, 1)
        if not (tested and self.reference == "best") or successes / episodes > s0 / n0:
            self._reference = (successes, episodes)
        self.retries, self.scale = 0, 1.0
        return "accept"

    @torch.no_grad()
    def before_step(self) -> None:
        """Records the accepted point ``θ0``; call right before the optimizer step."""
        self._origin = [p.detach().clone() for p in self.params]

    @torch.no_grad()
    def after_step(self) -> None:
        """Records the step ``Δ = θ - θ0``; call right after the optimizer step."""
        if self._origin is None:
            raise RuntimeError("SuccessStepCheck.after_step called without before_step.")
        self._delta = [p.detach() - o for p, o in zip(self.params, self._origin)]
        self.scale = 1.0

    @torch.no_grad()
    def _place(self) -> None:
        for p, o, d in zip(self.params, self._origin, self._delta):
            p.copy_(o + self.scale * d)

    def settle(self) -> None:
        """The point just accepted is final (the run's last step passed): no step is pending, so
        a later :meth:`judge` (a resumed run with more updates) does not test it again."""
        self._delta = None
        self.scale, self.retries = 1.0, 0

    @torch.no_grad()
    def restart_at(self, successes: int, episodes: int) -> None:
        """The parameters were moved elsewhere (e.g. :class:`PlateauRestart` restoring the best
        policy): they are the new accepted point ``θ0``, measured at ``successes`` of ``episodes``;
        no step is pending, so the next :meth:`judge` accepts (and re-measures) them."""
        self._origin, self._delta = None, None
        self._reference = (int(successes), int(episodes))
        self.scale, self.retries = 1.0, 0

    def state_dict(self) -> dict:
        return {"origin": self._origin, "delta": self._delta, "reference": self._reference,
                "scale": self.scale, "retries": self.retries, "num_rejected": self.num_rejected,
                "reference_mode": self.reference}

    def load_state_dict(self, state: dict) -> None:
        saved = state.get("reference_mode", "last")  # states before the key compared with the last point
        if saved != self.reference:
            raise ValueError(
                f"SuccessStepCheck: the state was saved with reference={saved!r}, this check has "
                f"reference={self.reference!r} (its saved rate means the {saved} accepted one); build "
                f"the check with reference={saved!r}."
            )
        self._origin, self._delta = state["origin"], state["delta"]
        self._reference = None if state["reference"] is None else tuple(int(v) for v in state["reference"])
        self.scale, self.retries = float(state["scale"]), int(state["retries"])
        self.num_rejected = int(state["num_rejected"])


class PlateauRestart:
    """``oes.lr_schedule=plateau``: a lower lr, from the best policy, once the online success stalls.

    Every judged policy's online success (the perturbed episodes of the Omega it filled) is
    compared with the best so far. After ``patience`` judged policies in a row that do not beat
    it, the lr is multiplied by ``gamma`` and, with ``restore`` (default), the parameters are put
    back at the best policy's weights: the run goes on from its best point with shorter steps
    instead of drifting further from it. That is :class:`torch.optim.lr_scheduler.ReduceLROnPlateau`
    (mode ``max``) plus the restore, but one stall earlier (torch lowers the lr after ``patience + 1``
    non-improving values); the metric is the online success rate, and a step the
    :class:`SuccessStepCheck` rejected counts as a judged policy too.

    The step from a stalled run's best is the one a decaying schedule would take only later:
    training seed 10 on 1e-4 then 3e-5 (``oes.lr_schedule=step``) peaked at 0.925 online after 4
    updates and drifted to 0.80-0.88 over the next 16 (docs/experiments.md, ``oes.keep_best`` on four more seeds).
    Measured there (one run, patience 4, Adam 1e-4): it held the run at its best (online 0.88-0.93,
    four restarts down to lr 8e-7) but did not lift it (kept 0.936, last 0.946 afresh), while the
    step check's ``reference="best"`` did (0.956 / 0.969; docs/experiments.md, "The step check against the best
    rate, and a plateau restart").

    Args:
        params (iterable of tensors): the parameters the optimizer steps.
        optim (torch.optim.Optimizer): its ``lr`` is lowered in place.
        patience (int): judged policies without a new best before a restart, >= 1.
        gamma (float): the lr factor of a restart, in (0, 1].
        restore (bool): also move the parameters back to the best policy's.

    Examples:
        >>> plateau = PlateauRestart(actor.parameters(), optim, patience=3, gamma=0.3)
        >>> if plateau.observe(successes, episodes):   # the parameters moved to the best policy
        ...     sampler.discard_stored()                 # the Omega just filled is not theirs
    """

    def __init__(self, params, optim, *, patience: int = 3, gamma: float = 0.3, restore: bool = True) -> None:
        self.params = [p for p in params]
        if not self.params:
            raise ValueError("PlateauRestart: no parameters.")
        self.check_settings(patience=patience, gamma=gamma, restore=restore)
        self.optim, self.patience, self.gamma, self.restore = optim, int(patience), float(gamma), bool(restore)
        self.best: tuple[int, int] | None = None  # (successes, episodes) of the best judged policy
        self._best_params: list[torch.Tensor] | None = None
        self.best_update: int | None = None
        self.wait = 0  # judged policies since the best one
        self.restarts: list[dict] = []
        # the next judged policy is the restored best, measured again: not a stall (with
        # patience 1 it would restart at once, again and again, and never take a step)
        self._remeasure = False

    @staticmethod
    def check_settings(*, patience, gamma, restore, prefix: str = "PlateauRestart: ",
                       names: tuple[str, str, str] = ("patience", "gamma", "restore")) -> None:
        """One clear error for a bad setting (``prefix`` + ``names``: what the caller calls them)."""
        if not is_int(patience, 1):
            raise ValueError(f"{prefix}{names[0]} must be an int >= 1 (judged policies without a new best "
                             f"online success before the lr is lowered), got {patience!r}.")
        if not 0 < float(gamma) <= 1:
            raise ValueError(f"{prefix}{names[1]} must be in (0, 1], got {gamma!r}.")
        if not isinstance(restore, bool):
            raise ValueError(f"{prefix}{names[2]} must be true or false, got {restore!r}.")

    @torch.no_grad()
    def observe(self, successes: int, episodes: int, update: int | None = None) -> bool:
        """Records the current parameters' online success (``successes`` of ``episodes``).

        Returns ``True`` when this was a restart that moved the parameters (``restore``): the
        episodes just counted belong to a policy that is gone, so the caller must discard them
        and measure the restored one (that measurement is not counted as a stall). ``update``:
        the number of updates the policy has had, kept to name the best one.
        """
        successes, episodes = int(successes), int(episodes)
        if episodes < 1 or not 0 <= successes <= episodes:
            raise ValueError(f"PlateauRestart.observe: {successes} successes of {episodes} episodes.")
        remeasure, self._remeasure = self._remeasure, False
        if self.best is None or successes / episodes > self.best[0] / self.best[1]:
            if not remeasure:  # a re-measurement is of the restored best's own weights: its label stays
                self.best_update = update
                self._best_params = [p.detach().clone() for p in self.params]
            self.best, self.wait = (successes, episodes), 0
            return False
        if remeasure:
            return False
        self.wait += 1
        if self.wait < self.patience:
            return False
        self.wait = 0
        lr_from = self.optim.param_groups[0]["lr"]
        for group in self.optim.param_groups:
            group["lr"] = group["lr"] * self.gamma
        self.restarts.append({"after_update": update, "rate": successes / episodes,
                              "best_update": self.best_update, "best_rate": self.best[0] / self.best[1],
                              "lr_from": lr_from, "lr_to": lr_from * self.gamma, "restored": self.restore})
        if not self.restore:
            return False
        for p, b in zip(self.params, self._best_params):
            p.copy_(b)
        self._remeasure = True
        return True

    def state_dict(self) -> dict:
        return {"best": self.best, "best_params": self._best_params, "best_update": self.best_update,
                "wait": self.wait, "restarts": list(self.restarts), "remeasure": self._remeasure}

    def load_state_dict(self, state: dict) -> None:
        self.best = None if state["best"] is None else tuple(int(v) for v in state["best"])
        self._best_params = state["best_params"]
        self.best_update, self.wait = state["best_update"], int(state["wait"])
        self.restarts = list(state["restarts"])
        self._remeasure = bool(state.get("remeasure", False))


def _step_check_settings(oes: DictConfig) -> dict | None:
    """``oes.step_check`` as :class:`SuccessStepCheck` keyword arguments; ``None`` when it is off."""
    check = oes.get("step_check", None) or {}
    if check.get("z", None) is None:
        return None
    return {"z": check.z, "shrink": check.get("shrink", 0.5), "max_retries": check.get("max_retries", 2),
            "reference": check.get("reference", "last")}


def make_oes_loss(cfg: DictConfig, actor, perturbation):
    """The recipe's :class:`~torchrl_oes.objectives.OnlineESLoss`, reading the chunk ``oes.target`` names.

    ``executed`` (the loss's own default, and the recipe's when the key is absent):
    ``("next", perturbation.executed_key)``, ``clip(refit(τ + ε))``.
    ``perturbed`` (``recipes/config/oes_maniskill.yaml``'s default): ``("next",
    perturbation.perturbed_key)``, ``τ + ε``: ``τ̂ - τ`` is then exactly
    the drawn ``ε``, the clip being part of the black box ``J(clip(τ + ε))``; with ``executed``,
    a policy output outside the bounds turns ``τ̂ - τ`` into a clipping correction that does not
    average to zero and, weighted by ``Σ J > 0``, pulls the policy whatever the outcomes were.
    ``oes.feedback_baseline=mean`` weights each trajectory by ``J - mean_Ω J`` instead of ``J``.
    """
    from torchrl_oes.objectives import OnlineESLoss

    loss_fn = OnlineESLoss(actor, feedback=cfg.oes.feedback, baseline=cfg.oes.get("feedback_baseline", None))
    key = perturbation.perturbed_key if cfg.oes.get("target", "executed") == "perturbed" else perturbation.executed_key
    loss_fn.set_keys(executed_action=("next", key))
    return loss_fn


def _scenes(cfg: DictConfig) -> dict:
    return scenes_from_cfg(cfg.env)


def replay_storage_size(num_envs: int, chunks_per_episode: int, omega_size: int) -> int:
    """Rows (chunks) of the Online-ES replay storage: room for ``8 (|Ω| + 4)`` finished episodes
    (Ω's successes gather among failures at a low success rate) and two running ones per env.

    It used to be ``num_envs · 4 (|Ω| + 4)`` episodes: 4 episodes fewer at ``num_envs=2`` (the CPU
    default: its recorded runs never filled either), but 21.5 M rows at 1024 GPU envs, ≈ 29 GB that
    ``LazyTensorStorage`` allocates on the GPU at the first write.
    """
    for value, name in ((num_envs, "num_envs"), (chunks_per_episode, "chunks_per_episode"), (omega_size, "omega_size")):
        require_int(value, f"replay_storage_size: {name}", 1)
    return chunks_per_episode * (8 * (omega_size + 4) + 2 * num_envs)


def _make_sampler(cfg: DictConfig):
    """The recipe's :class:`~torchrl_oes.data.SuccessRatioSampler` (Ω of ``oes.omega_size``)."""
    from torchrl_oes.data import SuccessRatioSampler

    oes = cfg.oes
    return SuccessRatioSampler(
        int(oes.omega_size), float(oes.success_fraction), feedback=oes.feedback,
        max_staleness=oes.max_staleness, in_flight_only=oes.get("in_flight_only", False),
        mirrored=bool(oes.mirrored),
        max_episodes_without_fill=oes.max_episodes_without_fill,
        success_key=feedback_success_key(oes),
    )


def _make_perturbation(cfg: DictConfig):
    from torchrl_oes.transforms import LinearSigma, StepwiseSigma, TrajectoryPerturbation

    oes = cfg.oes
    kwargs: dict[str, Any] = dict(
        noise=oes.noise, smoothing=oes.smoothing, mirrored=bool(oes.mirrored), seed=int(oes.seed)
    )
    if oes.get("sigma_steps", None) is not None:
        schedule = StepwiseSigma([float(oes.sigma), *(float(v) for v in oes.sigma_steps)])
        return TrajectoryPerturbation(sigma_schedule=schedule, **kwargs)
    if oes.sigma_end is None:
        return TrajectoryPerturbation(float(oes.sigma), **kwargs)
    schedule = LinearSigma(float(oes.sigma), float(oes.sigma_end), int(oes.anneal_updates))
    return TrajectoryPerturbation(sigma_schedule=schedule, **kwargs)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in d.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def failure_rate_lr(lr: float, successes: int, episodes: int, reference: float) -> float:
    """``oes.lr_schedule=failure_rate``: ``lr`` scaled by the online failure rate, capped at ``lr``.

    ``lr * min(1, f / f_ref)`` with ``f = 1 - successes / episodes`` the failure rate of the
    episodes the step is computed from and ``f_ref`` the first Omega's. Adam's step has about the
    same length whatever the gradient's size, and Omega's fixed S:F mix keeps the loss's scale
    from shrinking as the policy improves, so a constant lr keeps moving a policy that has
    converged; here the step shrinks with the failures that are left (the expected ES gradient
    vanishes as success -> 1). ``f_ref = 0`` (a first Omega without failures) gives ``lr``.
    """
    if episodes < 1 or not 0 <= successes <= episodes:
        raise ValueError(f"failure_rate_lr needs 0 <= successes <= episodes >= 1, got {successes} / {episodes}.")
    if reference <= 0:
        return lr
    return lr * min(1.0, (1.0 - successes / episodes) / reference)


def resume_mismatches(state: dict, cfg: DictConfig, sft_fingerprint: str | None = None) -> list[str]:
    """What keeps ``state`` (a saved :data:`STATE_FILE`) from resuming under ``cfg``; empty: nothing.

    A resumed run may change how long it runs and how it is evaluated (``_FREE_ON_RESUME``:
    ``oes.num_updates``, ``oes.max_chunks``, ``env.num_envs``, ``eval.*`` but ``eval.seed``, the
    logger, ...); everything else must be what the state was trained with, and the SFT baseline
    must be the same one (``sft`` cache key, and weights fingerprint ``sft_fingerprint`` when
    given: the weights are known only once the baseline is loaded).
    ``oes.lr`` may change too (the resumed steps use the new one; Adam's moments are kept unless
    ``oes.resume_optimizer=false``), except with ``oes.lr_schedule=cosine`` or ``step``, whose schedule
    was laid out from it; with cosine the schedule's length is ``oes.num_updates``, so that is fixed
    too (a step schedule's milestones are update counts: it may run longer).
    """
    from torchrl_oes.sft import cache_key

    if int(state.get("format", -1)) != STATE_FORMAT:
        return [f"state format {state.get('format')!r}, this version reads {STATE_FORMAT}"]
    old, now = _flat(state["config"]), _flat(OmegaConf.to_container(cfg, resolve=True))
    old = {**{k: v for k, v in _ADDED_DEFAULTS.items() if k not in old}, **old}
    missing = object()

    def free(key: str) -> bool:
        return any(key == k or key.startswith(k + ".") for k in _FREE_ON_RESUME)

    problems = [
        f"{key}: {old.get(key, '<absent>')!r} in the state, {now.get(key, '<absent>')!r} now"
        for key in sorted(set(old) | set(now))
        if not free(key) and old.get(key, missing) != now.get(key, missing)
    ]
    if now.get("oes.lr_schedule") == "cosine" and old.get("oes.num_updates") != now.get("oes.num_updates"):
        problems.append(f"oes.num_updates: {old.get('oes.num_updates')} in the state, "
                        f"{now.get('oes.num_updates')} now (the cosine lr schedule spans oes.num_updates)")
    if now.get("oes.lr_schedule") in ("cosine", "step", "plateau") and old.get("oes.lr") != now.get("oes.lr"):
        problems.append(f"oes.lr: {old.get('oes.lr')} in the state, {now.get('oes.lr')} now "
                        f"(the {now.get('oes.lr_schedule')} lr schedule was laid out from oes.lr)")
    if cfg.get("base_checkpoint", None) is None and state["sft_cache_key"] != cache_key(cfg.sft):
        problems.append(f"SFT baseline: cache key {state['sft_cache_key']} in the state, {cache_key(cfg.sft)} now")
    elif sft_fingerprint is not None and state["sft_fingerprint"] != sft_fingerprint:
        base = cfg.get("base_checkpoint", None)
        if base is None:
            problems.append(f"SFT baseline: weights {state['sft_fingerprint']} in the state, {sft_fingerprint} now "
                            "(same config, retrained weights)")
        else:
            problems.append(f"base_checkpoint {base}: weights {state['sft_fingerprint']} in the state, "
                            f"{sft_fingerprint} now (the file changed)")
    return problems


def load_base_checkpoint(path: str | Path, cfg: DictConfig):
    """The policy to adapt from a :class:`~torchrl_oes.modules.FlowMatchingActor` checkpoint.

    ``base_checkpoint=PATH`` replaces the demos + SFT step: an earlier run's ``oes_actor.pt``, an
    SFT checkpoint, or a flow policy trained elsewhere and saved with ``save_checkpoint``. The
    checkpoint's ``extra`` must name the env and control mode the recipe runs (``sft.env``), and
    its chunk size must be what the recipe's env chunks by; checked here, before any env exists.
    Returns ``(actor, path, device)`` like :func:`~torchrl_oes.sft.load_sft_baseline`.
    """
    from torchrl_oes.envs.maniskill import _sim_device
    from torchrl_oes.modules import FlowMatchingActor

    path = Path(str(path)).expanduser()
    try:
        actor = FlowMatchingActor.load_checkpoint(path)
    except Exception as err:  # noqa: BLE001  (one clear error for any unreadable file)
        raise ValueError(f"base_checkpoint: cannot load {path} as a FlowMatchingActor checkpoint: {err}") from err
    extra = dict(getattr(actor, "checkpoint_extra", {}) or {})
    sft_env = cfg.sft.env
    wanted = {"env_id": sft_env.env_id, "control_mode": sft_env.control_mode, "obs_mode": sft_env.obs_mode}
    wrong = [f"{k}={extra.get(k)!r} (the recipe runs {v!r})" for k, v in wanted.items() if extra.get(k, v) != v]
    if "env_id" not in extra or "control_mode" not in extra:
        wrong.append("no env_id / control_mode in its extra (save it with extra={'env_id': ..., "
                     "'control_mode': ..., 'chunk_size': ...})")
    if int(extra.get("chunk_size", actor.chunk_size)) != actor.chunk_size:
        wrong.append(f"chunk_size={extra['chunk_size']} in its extra, {actor.chunk_size} in its weights")
    if wrong:
        raise ValueError(f"base_checkpoint {path} does not fit this run: " + "; ".join(wrong))
    device = _sim_device(cfg.env.sim_backend)
    actor.eval()
    return actor.to(device), path, device


def _atomic_torch_save(obj, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)  # a crash while saving leaves the previous state intact


def make_oes_env(cfg: DictConfig, actor):
    """The recipe's rollout env for ``actor``: chunked ManiSkill env, action scaling, perturbation.

    Returns ``(env, perturbation)``: the env (batch ``[cfg.env.num_envs]``, seeded with
    ``oes.seed``) with the :class:`~torchrl_oes.transforms.TrajectoryPerturbation` that
    ``cfg.oes`` describes as its last transform. Episodes end at first success, or run to the
    horizon with ``oes.success=at_end`` (J from ``success_at_end``) or ``oes.mirrored`` (pairs stay
    in lock step; J then comes from ``success_once``), in which case ``actor.mirror_noise`` is
    switched on: rows ``2i`` / ``2i + 1`` share ``z``.
    """
    from torchrl_oes.envs import make_maniskill_env
    from torchrl_oes.evaluation import add_action_scaling

    oes, env_cfg, sft_env = cfg.oes, cfg.env, cfg.sft.env
    env = make_maniskill_env(
        sft_env.env_id, num_envs=int(env_cfg.num_envs), sim_backend=env_cfg.sim_backend,
        chunk_size=actor.chunk_size, parallel=bool(env_cfg.parallel), scenes=_scenes(cfg),
        control_mode=sft_env.control_mode, max_episode_steps=int(env_cfg.max_episode_steps),
        ignore_terminations=bool(oes.mirrored) or oes.get("success", "once") == "at_end",
    )
    try:
        env = add_action_scaling(env, actor)
        actor.mirror_noise = bool(oes.mirrored)
        perturbation = _make_perturbation(cfg)
        env.append_transform(perturbation)
        env.set_seed(int(oes.seed))
    except BaseException:
        env.close()  # no workers left behind (e.g. an actor whose action size the env does not take)
        raise
    return env, perturbation


def method_label(oes: DictConfig) -> str:
    """What the adapted policy is called in tables and plots: a control run is not the method."""
    return "Online-ES" if oes.get("control", None) is None else "outcome-blind control"


def add_final_point(curve: list, finals: dict, point: dict) -> bool:
    """Puts the final evaluation (``finals``: ``{"adapted": ..., "baseline": ...}``) on the curve.

    ``point`` says where: ``update``, ``chunks``, ``episodes``, ``train_s`` and ``weights_version``
    (``JudgeWindow.num_changes``: a backtrack, revert or restore changes it, not only an update).
    When the curve's last point measured the same weights (same update and version, e.g. the chunk
    budget ended the run in a later batch than its last update), the final evaluation replaces it
    if it ran more episodes. Otherwise it is a new point, also when only the version differs (the
    last step was rejected after its point: two points at that update, the later one the final
    evaluation's weights). A last point saved without a version (older states) counts as the same
    weights. Returns whether the curve took the final evaluation (a new or a replaced point)."""
    last = curve[-1] if curve else None
    if last is not None and last["update"] == point["update"] and \
            last.get("weights_version", point["weights_version"]) == point["weights_version"]:
        if last["adapted"]["num_episodes"] < finals["adapted"]["num_episodes"]:
            last.update(finals)
            return True
        return False
    curve.append({**point, **finals})
    return True


def run_online_es(cfg: DictConfig, *, run_dir: str | Path, overwrite: bool = False) -> dict:
    """Runs the whole Online-ES job described by ``cfg`` (see ``recipes/config/oes_maniskill.yaml``).

    Returns a summary dict (also written to ``run_dir/summary.json``) with the before/after
    evaluations, the curve, the training statistics, the printed ``table`` and the ``plot`` path.

    A fresh run (``oes.resume=false``) in a ``run_dir`` that already holds a run (its
    :data:`STATE_FILE` or ``summary.json``) is refused before any work, unless ``overwrite=True``
    (the benchmarks that re-run a variant in its own folder), which removes those files (and
    :data:`BEST_ACTOR_FILE`) first; the logger's CSV files are appended to.
    """
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.record.loggers import get_logger
    from tqdm.auto import tqdm

    from torchrl_oes.data import OmegaFillTimeout
    from torchrl_oes.evaluation import (
        EvalResult, curve_point_due, curve_scheduled, evaluate_policy, make_policy_env, per_scene_comparison,
        plot_per_scene,
        plot_success_curve,
    )
    from torchrl_oes.provenance import provenance
    from torchrl_oes.sft import (
        cache_key,
        inherited_extra,
        load_sft_baseline,
        validate_config,
        weights_fingerprint,
    )

    validate_oes_config(cfg)
    validate_config(cfg.sft)
    run_dir = Path(run_dir)
    t_start = time.perf_counter()
    oes, env_cfg, ev = cfg.oes, cfg.env, cfg.eval
    # ---- 0. resume: the saved training state is checked against the config before any work
    state_path, resume = run_dir / STATE_FILE, oes.get("resume", False)
    state = None
    if resume is True and not state_path.is_file():
        raise FileNotFoundError(
            f"oes.resume=true, but there is no training state {state_path}: point run_dir at the "
            "run to resume, or use oes.resume=auto (resume if it is there, else start fresh)."
        )
    if resume == "auto" and not state_path.is_file() and (run_dir / "summary.json").is_file() and not overwrite:
        raise FileExistsError(
            f"oes.resume=auto: run_dir {run_dir} holds a finished run (summary.json) without a training "
            f"state to resume (saved with oes.checkpoint_every=0?); a fresh run would overwrite it. "
            "Choose another run_dir."
        )
    if not resume:
        earlier = [f for f in (STATE_FILE, "summary.json") if (run_dir / f).is_file()]
        if earlier and overwrite:  # a benchmark re-running a variant in its own folder
            for name in (*earlier, BEST_ACTOR_FILE):
                (run_dir / name).unlink(missing_ok=True)
        elif earlier:
            raise FileExistsError(
                f"run_dir {run_dir} already holds a run ({', '.join(earlier)}); a fresh run would overwrite "
                "its training state and checkpoints and append to its logs. Resume it (oes.resume=true or "
                "auto), or choose another run_dir."
            )
    if resume and state_path.is_file():
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        problems = resume_mismatches(state, cfg)
        if not problems and int(state["updates"]) > int(oes.num_updates):
            problems = [f"the state has {state['updates']} updates, oes.num_updates={oes.num_updates}"]
        if problems:
            raise ValueError(f"cannot resume from {state_path}:\n  " + "\n  ".join(problems))
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(int(oes.seed))

    logger = None
    if cfg.logger.backend not in (None, "none", ""):
        logger = get_logger(cfg.logger.backend, logger_name=str(run_dir), experiment_name=cfg.logger.exp_name)

    def log(metrics: dict, step: int) -> None:
        if logger is not None:
            for name, value in metrics.items():
                logger.log_scalar(name, float(value), step=step)

    # ---- 1. the SFT baseline (cached) and the frozen no-update control
    # on the sim's device (a missing GPU sim fails here, before any work)
    if cfg.get("base_checkpoint", None) is not None:  # a given policy: no demos, no SFT
        actor, sft_path, device = load_base_checkpoint(cfg.base_checkpoint, cfg)
        base_name = "base"
    else:
        actor, sft_path, device = load_sft_baseline(cfg.sft, run_dir=run_dir / "sft", sim_backend=env_cfg.sim_backend,
                                                 overwrite=True)
        base_name = "SFT"
    # seed again after the SFT step, which consumes the global RNG only when it trains: the
    # adaptation then draws the same latents whether the SFT checkpoint came from the cache or not
    torch.manual_seed(int(oes.seed))
    baseline = copy.deepcopy(actor).eval()
    for p in baseline.parameters():
        p.requires_grad_(False)
    sft_fingerprint = weights_fingerprint(baseline.state_dict())
    if state is not None:
        problems = resume_mismatches(state, cfg, sft_fingerprint)  # now with the loaded weights
        if problems:
            raise ValueError(f"cannot resume from {state_path}:\n  " + "\n  ".join(problems))
        actor.load_state_dict(state["actor"])  # before the collector reads the policy
    sft_env = cfg.sft.env
    env_id, control_mode = sft_env.env_id, sft_env.control_mode
    scenes = _scenes(cfg)

    # ---- 2. envs: rollout env (perturbed, episodes end at first success) and evaluation env
    env, perturbation = make_oes_env(cfg, actor)
    if state is not None:
        # new episodes after a resume, not the first segment's again (the env states and the
        # partly filled Omega of the interrupted run are not saved)
        env.set_seed(int(oes.seed) + 104_729 * int(state["updates"]))

    eval_clip = bool(ev.get("clip_actions", True))

    def make_eval_env():
        return make_policy_env(
            actor, env_id, num_envs=int(ev.num_envs), scenes=scenes, control_mode=control_mode,
            max_episode_steps=int(env_cfg.max_episode_steps), sim_backend=env_cfg.sim_backend,
            parallel=bool(env_cfg.parallel),
            # as trained: the rollout env executes clip(tau + eps) to the perturbation's bounds
            clip_actions=(float(perturbation.low), float(perturbation.high)) if eval_clip else None,
        )

    def evaluate(policy, episodes: int, label: str):
        # A fresh eval env each time: ManiSkill's CPU sim carries state across episodes of a
        # reused env, so the same seed would not give the same episodes. Evaluation episodes are
        # independent: no latent shared between rows.
        mirror, policy.mirror_noise = policy.mirror_noise, False
        eval_env = make_eval_env()
        try:
            return evaluate_policy(
                policy, eval_env, num_episodes=episodes, seed=int(ev.seed),
                progress=bool(cfg.logger.progress), label=label,
            )
        finally:
            policy.mirror_noise = mirror
            eval_env.close()

    collector = None
    try:
        # ---- 3-4. collector, replay buffer with the ratio-aware sampler, loss, optimizer
        chunks_per_episode = -(-int(env_cfg.max_episode_steps) // actor.chunk_size)
        collector = Collector(
            env, actor, frames_per_batch=int(env_cfg.num_envs) * max(1, chunks_per_episode // 3),
            total_frames=-1, auto_register_policy_transforms=False,
        )
        sampler = _make_sampler(cfg)
        storage_size = replay_storage_size(int(env_cfg.num_envs), chunks_per_episode, int(oes.omega_size))
        rb = ReplayBuffer(storage=LazyTensorStorage(storage_size, device=device), sampler=sampler,
                          batch_size=int(oes.omega_size))
        loss_fn = make_oes_loss(cfg, actor, perturbation)
        params = [p for p in loss_fn.parameters() if p.requires_grad]
        if oes.optimizer == "adam":
            optim = torch.optim.Adam(params, lr=float(oes.lr))
        else:
            optim = torch.optim.SGD(params, lr=float(oes.lr))
        # cosine: lr decays from oes.lr to 0 over oes.num_updates; step: oes.lr times oes.lr_gamma after
        # each of oes.lr_milestones updates (both stepped once per accepted update)
        lr_schedule = oes.get("lr_schedule", "constant")
        scheduler = None
        if lr_schedule == "cosine":
            scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=int(oes.num_updates))
        elif lr_schedule == "step":
            scheduler = torch.optim.lr_scheduler.MultiStepLR(optim, milestones=list(oes.lr_milestones),
                                                             gamma=float(oes.lr_gamma))
        # failure_rate: each step's lr is oes.lr scaled by its Omega's online failure rate relative to
        # the first Omega's (failure_rate_lr); the reference is saved with the state
        failure_scaled = lr_schedule == "failure_rate"
        failure_reference = None
        control_rng = torch.Generator().manual_seed(int(oes.seed) + 7919)
        check_settings = _step_check_settings(oes)
        step_check = None if check_settings is None else SuccessStepCheck(params, **check_settings)
        # plateau: the lr times oes.lr_gamma, from the best policy's weights, after oes.lr_patience
        # judged policies without a new best online success
        plateau = None if lr_schedule != "plateau" else PlateauRestart(
            params, optim, patience=int(oes.get("lr_patience", 3)), gamma=float(oes.get("lr_gamma", 0.3)),
            restore=bool(oes.get("lr_restore_best", True)))
        optimizer_resets = [] if state is None else list(state.get("optimizer_resets", []))
        lr_changes = [] if state is None else list(state.get("lr_changes", []))
        if state is not None:
            optim.load_state_dict(state["optimizer"])  # the lr (and a schedule's position) go on either way
            saved_lr = float(state["config"]["oes"]["lr"])
            if float(oes.lr) != saved_lr:  # a new lr for the resumed steps (constant / failure_rate schedules only)
                for group in optim.param_groups:
                    group["lr"] = float(oes.lr)
                lr_changes.append({"after_update": int(state["updates"]), "from": saved_lr, "to": float(oes.lr)})
            if not oes.get("resume_optimizer", True):
                # oes.resume_optimizer=false: Adam's moments and step count start from zero, as in a
                # new run from this checkpoint; everything else (RNGs, sampler, check) goes on
                optim.state.clear()
                if optimizer_resets[-1:] != [int(state["updates"])]:
                    optimizer_resets.append(int(state["updates"]))
            if step_check is not None and state.get("step_check") is not None:
                step_check.load_state_dict(state["step_check"])
            if plateau is not None and state.get("plateau") is not None:
                plateau.load_state_dict(state["plateau"])
            if scheduler is not None:
                scheduler.load_state_dict(state["scheduler"])
            failure_reference = state.get("failure_reference")
            perturbation.load_state_dict(state["perturbation"])  # sigma and the schedule's position
            sampler.update_policy_version(int(state.get("sampler_version", state["updates"])))
            sampler.load_counters(state.get("sampler_counters", {}))  # the logged totals go on
            rng = state["rng"]
            torch.set_rng_state(rng["torch"])  # the policy's latent draws
            if rng.get("cuda") is not None and device.type == "cuda":
                torch.cuda.set_rng_state(rng["cuda"], device)
            if rng.get("perturbation") is not None:
                perturbation._get_generator(device).set_state(rng["perturbation"])
            control_rng.set_state(rng["control"])

        # ---- 5. loop: collect until Omega fills, one update per Omega, evaluate on a schedule
        curve: list[dict] = []
        # eval.baseline=false skips the no-update control's evaluations (a caller that runs several
        # configs at one eval seed evaluates it once; see benchmarks/oes_ablations.py)
        with_baseline = bool(ev.get("baseline", True))

        # The frozen baseline's evaluation is a function of (episodes, eval seed) alone: a fresh eval
        # env each time makes it reproducible, so each episode count is run once and reused at every
        # later point (eval.reuse_baseline=false runs it again each time, e.g. on a nondeterministic sim).
        # Before the first update the adapted policy is the baseline, so that evaluation is shared too.
        reuse_baseline = bool(ev.get("reuse_baseline", True))
        baseline_results: dict[int, object] = {}

        def evaluate_baseline(episodes: int, label: str):
            if not reuse_baseline:
                return evaluate(baseline, episodes, label)
            if episodes not in baseline_results:
                baseline_results[episodes] = evaluate(baseline, episodes, label)
            return baseline_results[episodes]

        def eval_point(update: int, episodes: int) -> dict:
            point = {"update": update, "chunks": env_chunks, "episodes": episodes_run,
                     "clip_actions": eval_clip, "train_s": train_clock(),  # read before this point's evaluations run
                     "weights_version": window.num_changes}  # a backtrack / revert / restore changes it too
            if update == 0 and reuse_baseline:  # no update yet: the adapted policy is the baseline
                adapted = evaluate_baseline(episodes, f"{base_name}@{update}")
            else:
                adapted = evaluate(actor, episodes, f"adapted@{update}")
            point["adapted"] = adapted.to_dict(episodes=False)
            metrics = {**adapted.metrics("eval/"), "time/train_s": point["train_s"]}
            if with_baseline:
                base = evaluate_baseline(episodes, f"baseline@{update}")
                point["baseline"] = base.to_dict(episodes=False)
                metrics.update(base.metrics("eval_baseline/"))
            log(metrics, update)
            curve.append(point)
            return point

        updates, episodes_run, successes_run, env_chunks = 0, 0, 0, 0
        weights_of = 0  # the update count whose weights the actor holds (a plateau restore, a revert: an earlier one)
        step_origin = 0  # where the last step started (a revert goes back there)
        # the finished episodes that measure the current policy (oes.judge_window)
        window = JudgeWindow(oes.get("judge_window", "finished"), done_key=("next", "done"),
                             success_key=sampler.success_key, traj_key=sampler.traj_key)
        pairs_run, discordant_run = 0, 0  # mirrored pairs finished / with different outcomes
        # evaluation time: eval_time during training (not training time), eval_outside before / after it
        eval_time, eval_outside, t_train = 0.0, 0.0, None
        # earlier segments of a resumed run: their clocks, and the updates at which each resume began
        offsets, resumed = {"train_s": 0.0, "eval_s": 0.0, "total_s": 0.0}, []
        stats: list[dict] = []
        rejections: list[dict] = []  # oes.step_check: the steps it rejected (not in stats: no update)
        best = None  # oes.keep_best: the judged point with the highest online success so far
        if state is not None:
            best = state.get("best")
            if best is not None and not bool(oes.get("keep_best", False)):
                best = None  # keep_best turned off at this resume: no kept policy is reported
            if best is not None:
                # measured against the last policy of the saved run: this run's last is another
                best = {k: v for k, v in best.items() if k != "same_as_last"}
            c = state["counters"]
            updates, episodes_run, successes_run = int(state["updates"]), c["episodes"], c["online_successes"]
            weights_of = int(state.get("weights_of", updates))  # older states: the update count
            step_origin = int(state.get("step_origin", max(0, updates - 1)))
            env_chunks, pairs_run, discordant_run = c["chunks"], c["pairs"], c["discordant_pairs"]
            if state.get("judge_window") is not None:
                window.load_state_dict(state["judge_window"])
            else:  # saved before JudgeWindow: the episodes since the last judged Omega, counted by its rule
                window.load_state_dict({"pending": [episodes_run - int(c.get("judged_episodes", episodes_run)),
                                                    successes_run - int(c.get("judged_successes", successes_run))]})
            stats, curve, offsets = list(state["stats"]), list(state["curve"]), dict(state["time"])
            rejections = list(state.get("rejections", []))
            resumed = [*state["resumed"], updates]
            # reused only when they ran the same execution (a resume may change eval.clip_actions;
            # a state saved before that setting existed evaluated as _ADDED_DEFAULTS says)
            saved_clip = state["config"].get("eval", {}).get("clip_actions", _ADDED_DEFAULTS["eval.clip_actions"])
            same_clip = bool(saved_clip) == eval_clip
            # and on the same episodes: the latents and the workers' seeds follow eval.num_envs
            same_envs = state["config"].get("eval", {}).get("num_envs") == ev.num_envs
            if ev.get("reuse_baseline", True) and same_clip and same_envs:
                baseline_results.update({int(n): EvalResult.from_dict(d) for n, d in state["baseline_results"].items()})
            print(f"Online-ES: resumed from {state_path} after {updates} updates "
                  f"({episodes_run} episodes, {env_chunks} chunks)"
                  + ("; the optimizer's moments start from zero" if not oes.get("resume_optimizer", True) else "")
                  + (f"; lr {lr_changes[-1]['from']:g} -> {float(oes.lr):g}"
                     if lr_changes and lr_changes[-1]["after_update"] == updates else "") + ".")

        def train_clock() -> float:
            """Seconds spent collecting and updating so far (evaluations excluded)."""
            return offsets["train_s"] + (0.0 if t_train is None else time.perf_counter() - t_train - eval_time)

        every_save = int(oes.get("checkpoint_every", 1))
        saved_config, saved_key = OmegaConf.to_container(cfg, resolve=True), cache_key(cfg.sft)

        def save_actor(path: Path, model=None, num_updates: int | None = None, **extra) -> None:
            """The adapted policy (or ``model``, a copy after ``num_updates``) as a loadable checkpoint
            (``oes_actor.pt``; ``oes.actor_checkpoints``, ``oes.keep_best``)."""
            model = actor if model is None else model
            # the policy without the run's mirrored latents (oes.mirrored): an evaluation of the
            # file would otherwise run each pair of envs on one latent sequence, counting episodes twice
            mirror, model.mirror_noise = model.mirror_noise, False
            try:
                model.save_checkpoint(path, extra={
                    **inherited_extra(actor),
                    # the horizon and sim it was adapted with (the evaluation CLI's defaults; the SFT
                    # checkpoint's may differ: env.max_episode_steps, env.sim_backend)
                    "max_episode_steps": int(env_cfg.max_episode_steps), "sim_backend": str(env_cfg.sim_backend),
                    # the scenes it was adapted on (the evaluation CLI's default --scene-seed)
                    "train_scenes": dict(scenes),
                    **({"eval_fixed_scene_seed": int(scenes["seed"])} if scenes["mode"] == "fixed" else {}),
                    "oes_config": OmegaConf.to_container(cfg.oes, resolve=True),
                    "oes_updates": updates if num_updates is None else num_updates,
                    "sft_checkpoint": str(sft_path), **extra,
                })
            finally:
                model.mirror_noise = mirror

        # oes.actor_checkpoints: update counts after which the policy is also saved on its own
        # (run_dir/oes_actor_{N}.pt), to evaluate points of the run afterwards
        actor_checkpoints = {int(u) for u in (oes.get("actor_checkpoints") or [])}
        keep_best = bool(oes.get("keep_best", False))
        best_pending: dict = {}  # oes.keep_best: the best policy's weights, not yet on disk

        def save_best() -> None:
            """Writes the kept best policy when it changed. It goes to disk with the training state
            that records it, and before the final evaluation, so a resumed run finds the file its
            state describes (with oes.checkpoint_every=0 the loop writes it at once instead)."""
            weights = best_pending.pop("weights", None)
            if weights is None:
                return
            kept = copy.deepcopy(actor)
            kept.load_state_dict(weights)
            save_actor(run_dir / BEST_ACTOR_FILE, model=kept, num_updates=best["update"], best=best)

        def save_state(train_s: float | None = None) -> None:
            """The training state after ``updates`` updates, for ``oes.resume`` (atomic write)."""
            save_best()
            gen = perturbation.generator
            _atomic_torch_save({
                "format": STATE_FORMAT, "config": saved_config,
                "sft_cache_key": saved_key, "sft_fingerprint": sft_fingerprint,
                "updates": updates, "weights_of": weights_of, "step_origin": step_origin, "actor": actor.state_dict(), "optimizer": optim.state_dict(),
                "scheduler": None if scheduler is None else scheduler.state_dict(),
                "failure_reference": failure_reference,
                "perturbation": perturbation.state_dict(),
                "rng": {"torch": torch.get_rng_state(),
                        "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
                        "perturbation": None if gen is None else gen.get_state(),
                        "control": control_rng.get_state()},
                "counters": {"episodes": episodes_run, "online_successes": successes_run,
                             "chunks": env_chunks, "pairs": pairs_run, "discordant_pairs": discordant_run},
                "judge_window": window.state_dict(),
                "sampler_version": sampler.policy_version, "sampler_counters": sampler.counters(),
                "step_check": None if step_check is None else step_check.state_dict(),
                "plateau": None if plateau is None else plateau.state_dict(),
                "final_verdict": final_verdict,
                "stats": stats, "curve": curve, "rejections": rejections,
                "baseline_results": {str(n): r.to_dict() for n, r in baseline_results.items()},
                "time": {"train_s": train_clock() if train_s is None else train_s,
                         "eval_s": offsets["eval_s"] + eval_time + eval_outside,
                         "total_s": offsets["total_s"] + time.perf_counter() - t_start},
                "resumed": resumed, "optimizer_resets": optimizer_resets, "lr_changes": lr_changes, "best": best,
            }, state_path)

        scheduled = curve_scheduled(ev)
        max_chunks = oes.get("max_chunks", None)

        def budget_reached() -> bool:
            """Whether the chunks collected reached ``oes.max_chunks`` (the run ends after this batch)."""
            return max_chunks is not None and env_chunks >= int(max_chunks)

        # the curve's first point: update 0 of a fresh run, or, on resume, the saved update's when
        # the saved run stopped during that point's evaluation (the state is saved before it, and
        # the weights are the saved ones)
        first_point = 0 if state is None else updates
        if scheduled and (state is None or (
                0 < updates < int(oes.num_updates) and not budget_reached()
                and (not curve or curve[-1]["update"] != updates)
                and curve_point_due(curve, update=updates, chunks=env_chunks, eval_cfg=ev))):
            t_eval0 = time.perf_counter()
            eval_point(first_point, int(ev.episodes))
            eval_outside += time.perf_counter() - t_eval0
        bar = tqdm(total=int(oes.num_updates), initial=updates, desc="Online-ES updates",
                   disable=not cfg.logger.progress)
        control = oes.get("control", None)
        method = method_label(oes)
        # oes.step_check.final: the last step is judged like the others before the run ends (one
        # more Omega of episodes; rejected -> shortened / reverted, then judged again)
        final_check = step_check is not None and bool((oes.get("step_check", None) or {}).get("final", False))
        final_verdict = state.get("final_verdict") if state is not None else None
        if state is not None and int(state["updates"]) < int(oes.num_updates):
            final_verdict = None  # more updates: the new last step is the one to judge

        def collecting() -> bool:
            """Whether the run still needs episodes: updates to make, or its last step to judge."""
            return updates < int(oes.num_updates) or (final_check and final_verdict is None and updates > 0)
    except BaseException:
        # setup failed (a state that does not load, an interrupted first evaluation, ...): the
        # rollout env and its workers do not outlive the call
        if collector is not None:
            collector.shutdown(raise_on_error=False)
        elif not env.is_closed:
            env.close()
        raise

    t_train = t_postfix = time.perf_counter()
    try:
        # a resumed run that already has its updates (and, with oes.step_check.final, whose last
        # step was judged), or whose chunk budget is spent, goes straight to the final evaluation
        if collecting() and budget_reached():
            print(f"Online-ES: chunk budget oes.max_chunks={max_chunks} already reached ({env_chunks} chunks, "
                  f"{updates} updates): no more collection.")
        for batch in (collector if collecting() and not budget_reached() else ()):
            flat = batch.reshape(-1)
            env_chunks += flat.numel()
            done = flat["next", "done"].reshape(-1)
            episodes_run += int(done.sum())
            # online (perturbed) outcomes of the finished episodes, the quantity ES climbs
            successes_run += int(flat[sampler.success_key].reshape(-1)[done].sum())
            window.observe(flat)
            if oes.mirrored:
                # pairs (rows 2i, 2i+1) run in lock step: they finish at the same step, so a
                # pair's two outcomes sit side by side; real outcomes, before any control
                pairs_run, discordant_run = _count_pairs(batch, sampler.success_key, pairs_run, discordant_run)
            if control == "random_outcome":
                randomize_outcomes(flat, sampler.success_key, done, successes_run / max(1, episodes_run),
                                   generator=control_rng)
            rb.extend(flat)
            # an Omega needs at least one episode of the current policy finished since the last
            # one: left-overs alone (the surplus of the last fill) would be judged by the step
            # check on no new data; under oes.judge_window=cohort, all of the cohort's episodes
            while collecting() and window.pending[0] > 0 and rb.can_sample() and window.judgeable():
                omega = rb.sample()
                # the current policy's online success: its episodes finished since the last Omega
                n_new, s_new = window.take()
                if keep_best and n_new > 0 and (best is None or s_new / n_new > best["online_success"]):
                    # the policy that filled this Omega (before any step or backtrack) is the best so far
                    best = {"update": weights_of, "online_success": s_new / n_new, "judged_episodes": n_new,
                            "judged_successes": s_new, "step_scale": None if step_check is None else step_check.scale}
                    if every_save:  # held until the state that records it is saved
                        best_pending["weights"] = {k: v.detach().clone() for k, v in actor.state_dict().items()}
                    else:  # no state is saved: the file at once, from the policy itself
                        save_actor(run_dir / BEST_ACTOR_FILE, best=best)
                if plateau is not None and n_new > 0:
                    restarts_before = len(plateau.restarts)
                    moved = plateau.observe(s_new, n_new, update=weights_of)
                    if len(plateau.restarts) > restarts_before:
                        restart = plateau.restarts[-1]
                        log({"train/lr_restarts": len(plateau.restarts), "train/lr_now": restart["lr_to"]}, updates)
                        bar.set_postfix({"lr": f"{restart['lr_to']:.2g}", "from_best": restart["best_update"]})
                    if moved:
                        # the online success stalled: the parameters are back at the best policy's
                        # (lower lr); this Omega's episodes, and those still running, are not
                        # theirs. The step check takes the best point as its accepted one.
                        if step_check is not None:
                            step_check.restart_at(*plateau.best)
                        weights_of = plateau.best_update  # the best policy's weights, not the last update's
                        sampler.discard_stored()
                        window.policy_changed()
                        collector.update_policy_weights_()
                        if every_save:
                            save_state()
                        continue
                if step_check is not None:
                    judged_scale = step_check.scale  # where the judged parameters sit on the step
                    verdict = step_check.judge(s_new, max(n_new, 1))
                    if verdict != "accept":
                        if verdict == "revert":
                            weights_of = step_origin  # back to where the rejected step started
                        # the policy that filled this Omega is rejected: its episodes, and those
                        # still running, never reach the loss; the next Omega judges the new point
                        sampler.discard_stored()
                        window.policy_changed()
                        collector.update_policy_weights_()
                        log({"train/rejected_steps": step_check.num_rejected,
                             "train/step_scale": step_check.scale}, updates)
                        rejections.append({
                            "after_update": updates, "verdict": verdict, "episodes": episodes_run,
                            "online_successes": successes_run, "judged_episodes": n_new,
                            "judged_successes": s_new, "step_scale": step_check.scale})
                        bar.set_postfix({"rejected": step_check.num_rejected, "scale": step_check.scale})
                        if every_save:
                            save_state()
                        continue
                    if updates >= int(oes.num_updates):
                        # the last step passed (or the reverted point was measured): done
                        final_verdict = {"after_update": updates, "judged_episodes": n_new,
                                         "judged_successes": s_new, "step_scale": judged_scale,
                                         "rejected": step_check.num_rejected}
                        step_check.settle()  # a resume with more updates steps from here
                        if every_save:
                            save_state()
                        break
                    step_check.before_step()
                    step_origin = weights_of  # the weights a revert of this step goes back to
                if failure_scaled:
                    if failure_reference is None:
                        failure_reference = 1.0 - s_new / max(n_new, 1)
                    lr_now = failure_rate_lr(float(oes.lr), s_new, max(n_new, 1), failure_reference)
                    for group in optim.param_groups:
                        group["lr"] = lr_now
                out = loss_fn(omega)
                optim.zero_grad()
                out["loss_oes"].backward()
                if oes.grad_clip is not None:
                    torch.nn.utils.clip_grad_norm_(params, float(oes.grad_clip))
                lr_used = optim.param_groups[0]["lr"]
                optim.step()
                if not all(bool(torch.isfinite(p).all()) for p in params):
                    # before anything saves them: a resume (or the best-policy file) would load NaN weights
                    raise FloatingPointError(
                        f"Online-ES: update {updates + 1} (oes.lr={lr_used}, loss_oes={float(out['loss_oes'])}) "
                        "made the policy's weights non-finite; the run stops here and the state saved "
                        f"after update {updates} is kept. Lower oes.lr or set oes.grad_clip."
                    )
                if step_check is not None:
                    step_check.after_step()
                if scheduler is not None:
                    scheduler.step()
                sampler.update_policy_version()
                # the sigma this Omega's policy ran at, and the next one's (an annealed schedule)
                sigma, sigma_next = float(perturbation.sigma), perturbation.step_schedule()
                window.policy_changed()
                collector.update_policy_weights_()
                updates += 1
                weights_of = updates
                row = {k: float(v.detach()) for k, v in out.items()}
                made_of = sampler.last_omega  # its staleness: trajectories in flight / left over
                row.update(update=updates, sigma=sigma, sigma_next=float(sigma_next), episodes=episodes_run, chunks=env_chunks, lr=lr_used,
                           online_successes=successes_run, judged_episodes=n_new, judged_successes=s_new,
                           omega_in_flight=made_of["num_in_flight"], omega_left_over=made_of["num_left_over"],
                           omega_version=made_of["policy_version"], omega_oldest_version=made_of["oldest_version"],
                           dropped_stale=made_of["num_dropped_stale"], judge_left_out=window.num_left_out)
                if oes.mirrored:
                    row.update(pairs=pairs_run, discordant_pairs=discordant_run)
                    log({"train/pairs": pairs_run, "train/discordant_pairs": discordant_run}, updates)
                stats.append(row)
                log({"loss/oes": row["loss_oes"], "train/num_success": row["num_success"],
                     "train/num_failure": row["num_failure"], "train/drift": row.get("drift", 0.0),
                     "train/noise_norm": row.get("noise_norm", 0.0), "train/sigma": sigma,
                     "train/feedback_baseline": row["feedback_baseline"],
                     "train/episodes": episodes_run, "train/online_successes": successes_run,
                     "train/omega_in_flight": row["omega_in_flight"], "train/omega_left_over": row["omega_left_over"],
                     "train/dropped_stale": row["dropped_stale"]}, updates)
                bar.update(1)
                # the last update's point is the final evaluation below (more episodes); the
                # chunk budget ends the run after this batch too, and no other update can follow in
                # it: take() empties the window, and a batch's episodes are counted before its
                # first Omega, so each batch judges (and updates) at most once
                last_update = updates == int(oes.num_updates) or budget_reached()
                last_with_final = last_update and int(ev.final_episodes)
                due = every_save and (updates % every_save == 0 or last_update)
                if due:
                    save_state()  # before the evaluation: a crash there keeps this update
                if updates in actor_checkpoints:
                    save_actor(run_dir / f"oes_actor_{updates}.pt")
                if curve_point_due(curve, update=updates, chunks=env_chunks, eval_cfg=ev) and not last_with_final:
                    t_eval = time.perf_counter()
                    eval_point(updates, int(ev.episodes))
                    eval_time += time.perf_counter() - t_eval
                    if due:
                        save_state()  # and after it, with its point of the curve
            if not collecting():
                break
            if time.perf_counter() - t_postfix > 2.0:
                # an update can take minutes of collection: show how far Omega has filled
                bar.set_postfix(_fill_postfix(sampler.last_status, updates + 1, episodes_run, successes_run))
                t_postfix = time.perf_counter()
            if budget_reached():
                print(f"Online-ES: chunk budget oes.max_chunks={max_chunks} reached after {updates} updates.")
                break
    except OmegaFillTimeout as err:
        print(f"Online-ES stopped after {updates} updates: {err}")
        if every_save and updates:
            save_state()  # before the final evaluation: a kill there keeps every update
    finally:
        train_time = train_clock()  # before the teardown: shutting the workers down is not training
        bar.close()
        collector.shutdown()
    ckpt = run_dir / "oes_actor.pt"
    save_actor(ckpt)  # the trained policy on disk before the final evaluation (saved again after)
    save_best()

    # ---- final before/after evaluation (same seed, same scenes) and outputs
    final = {}
    t_final = time.perf_counter()
    if int(ev.final_episodes):
        if with_baseline:
            final["baseline"] = evaluate_baseline(int(ev.final_episodes), f"baseline ({base_name}, no updates)")
        final["adapted"] = evaluate(actor, int(ev.final_episodes), f"{method} ({updates} updates)")
        if best is not None and (run_dir / BEST_ACTOR_FILE).is_file():
            # oes.keep_best: the kept policy on the same episodes, unless it is the last one
            kept_sd = torch.load(run_dir / BEST_ACTOR_FILE, map_location=device, weights_only=False)["state_dict"]
            best["same_as_last"] = all(torch.equal(v, kept_sd[k]) for k, v in actor.state_dict().items())
            if not best["same_as_last"]:
                kept = copy.deepcopy(actor)
                kept.load_state_dict(kept_sd)
                final["kept"] = evaluate(kept, int(ev.final_episodes), f"kept best (after {best['update']} updates)")
    eval_outside += time.perf_counter() - t_final
    finals = {k: v.to_dict(episodes=False) for k, v in final.items()}  # json-able, used below
    on_curve = True  # no curve: the final evaluation is the logger's only point
    if scheduled and final:
        on_curve = add_final_point(curve, finals, {"update": updates, "chunks": env_chunks, "episodes": episodes_run,
                                                   "train_s": train_time, "clip_actions": eval_clip,
                                                   "weights_version": window.num_changes})
    if final and on_curve:
        # the TorchRL logger's last point of the curve (the last update's point is this one); not again
        # when the curve already had it (a resumed finished run evaluates the same weights again)
        log({**final["adapted"].metrics("eval/"),
             **(final["baseline"].metrics("eval_baseline/") if "baseline" in final else {}),
             **(final["kept"].metrics("eval_kept/") if "kept" in final else {}),
             "time/train_s": train_time}, updates)
    if every_save and updates:
        # again with the final evaluation: a later resume (more updates) keeps this point of the
        # curve and reuses the baseline's result
        save_state(train_time)

    save_actor(ckpt)
    lines = [f"Online-ES on {env_id} ({control_mode}), scenes={scenes}, {updates} updates, "
             f"{episodes_run} training episodes, {env_chunks} chunks",
             f"{'policy':34s}{'n':>6s}{'success_once':>14s}{'95% CI':>18s}{'success_at_end':>16s}"]
    for name, res in final.items():
        lo, hi = res.success_once_ci
        lines.append(f"{res.label:34s}{res.num_episodes:6d}{res.success_once:14.3f}"
                     f"{f'[{lo:.3f}, {hi:.3f}]':>18s}{res.success_at_end:16.3f}")
    per_scene, per_scene_plot = [], None
    if scenes["mode"] != "fixed" and final:
        # scenes vary: the per-scene breakdown of the final evaluations, as rows and bars
        per_scene = per_scene_comparison(finals)
        per_scene_plot = str(plot_per_scene(
            finals, run_dir / "per_scene.png",
            f"{method}, {env_id}, {scenes['mode']} scenes: final success per scene",
            labels={"adapted": method}))
        if {"baseline", "adapted"} <= set(finals):
            up = sum(r["adapted_rate"] > r["baseline_rate"] for r in per_scene)
            down = sum(r["adapted_rate"] < r["baseline_rate"] for r in per_scene)
            lines.append(f"per scene ({len(per_scene)} scenes, see per_scene.png): adapted above "
                         f"the baseline on {up}, below on {down}, equal on {len(per_scene) - up - down}")
    if best is not None:
        lines.append(f"best online success {best['online_success']:.3f} ({best['judged_successes']} / "
                     f"{best['judged_episodes']} perturbed episodes) after {best['update']} updates: "
                     f"{run_dir / BEST_ACTOR_FILE}"
                     + (" (the same weights as the last policy)" if best.get("same_as_last") else ""))
    for r in [] if plateau is None else plateau.restarts:
        lines.append(f"lr_schedule=plateau: online {r['rate']:.3f} after {r['after_update']} updates, best "
                     f"{r['best_rate']:.3f} after {r['best_update']}: lr {r['lr_from']:.3g} -> {r['lr_to']:.3g}"
                     + (f", back to the policy after {r['best_update']}" if r["restored"] else ""))
    table = "\n".join(lines)
    plot = None
    if curve:
        plot = str(plot_success_curve(curve, run_dir / "success_curve.png",
                                      f"{method}, {env_id}, {scenes['mode']} scene", method))
    summary = {
        "env_id": env_id, "control_mode": control_mode, "scenes": scenes,
        "updates": updates, "episodes": episodes_run, "online_successes": successes_run,
        "chunks": env_chunks,
        **({"pairs": pairs_run, "discordant_pairs": discordant_run} if oes.mirrored else {}),
        "final": finals, "eval_clip_actions": eval_clip,
        "curve": curve, "train_stats": stats, "rejections": rejections,
        "final_check": final_verdict, "table": table, "plot": plot,
        "per_scene": per_scene, "per_scene_plot": per_scene_plot,
        "time": {"train_s": train_time, "eval_s": offsets["eval_s"] + eval_time + eval_outside,
                 "total_s": offsets["total_s"] + time.perf_counter() - t_start},
        "checkpoint": str(ckpt), "sft_checkpoint": str(sft_path), "sft_fingerprint": sft_fingerprint,
        "provenance": provenance(),
        "state": str(state_path) if state_path.is_file() else None, "resumed": resumed,
        "optimizer_resets": optimizer_resets, "lr_changes": lr_changes,
        "lr_restarts": None if plateau is None else plateau.restarts,
        "best": None if best is None else {**best, "checkpoint": str(run_dir / BEST_ACTOR_FILE)},
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary


def _fill_postfix(status: dict, update: int, episodes: int, successes: int) -> dict:
    """The progress bar's postfix while Ω fills: what the next update still waits for.

    ``status`` is :attr:`SuccessRatioSampler.last_status`; ``S`` / ``F`` read "available /
    needed" for update ``update``, ``online`` is the running success rate of the perturbed
    rollouts (the quantity ES climbs).
    """
    s_have, f_have = status["num_successes"], status["num_failures"]
    s_need, f_need = status["needed_successes"], status["needed_failures"]
    return {
        "next": update,
        "S": f"{min(s_have, s_need)}/{s_need}",
        "F": f"{min(f_have, f_need)}/{f_need}",
        "eps": episodes,
        "online": f"{successes / max(1, episodes):.3f}",
    }


def _count_pairs(batch, success_key, pairs: int, discordant: int) -> tuple[int, int]:
    """Adds the mirrored pairs that finish in ``batch`` (``[envs, time]``, rows ``2i`` / ``2i + 1``)
    to ``pairs`` and those whose two outcomes differ to ``discordant``.

    A discordant share near ``2p(1 - p)`` (independent episodes at success rate ``p``) means the
    outcome is set by ε rather than by the policy; near 0, the outcome varies smoothly with ε.
    """
    done = batch["next", "done"].reshape(batch.shape[0], -1)
    success = batch[success_key].reshape(batch.shape[0], -1).bool()
    if done.shape[0] % 2:
        raise ValueError(f"mirrored pairs need an even number of env rows, got {done.shape[0]}.")
    if not torch.equal(done[0::2], done[1::2]):
        raise RuntimeError("mirrored pairs finished at different steps: they are not in lock step.")
    ended = done[0::2]
    return (pairs + int(ended.sum()),
            discordant + int((success[0::2] != success[1::2])[ended].sum()))


def _task_config(cfg: DictConfig, task: str) -> DictConfig:
    """``cfg`` for one task of a multi-task run: ``sft.env.env_id = task``, ``tasks = null``."""
    task_cfg = copy.deepcopy(cfg)
    with open_dict(task_cfg):
        task_cfg.sft.env.env_id = str(task)
        task_cfg.tasks = None
    return task_cfg


def run_online_es_tasks(cfg: DictConfig, *, run_dir: str | Path) -> dict:
    """Online-ES on each task of ``cfg.tasks`` in turn, with one summary table and bar plot.

    Every task gets the whole single-task job of :func:`run_online_es` (its own demos and SFT
    baseline, cached per task; the same ``oes`` / ``env`` / ``eval`` settings) under
    ``run_dir/<task>``. Each task adapts its own policy: the state observations of ManiSkill tasks
    differ in size, so one shared policy over tasks (the paper's multi-GPU, one-task-per-GPU
    setting) would need a shared observation encoder, which the state-based policies here lack.
    Every task's config is checked before the first task starts. Returns ``{"tasks": {task:
    summary}, "pooled": ..., "table": str, "plot": path}``, also in ``run_dir/tasks_summary.json``.
    """
    from torchrl_oes.evaluation import wilson_interval
    from torchrl_oes.sft import validate_config

    tasks = list(cfg.tasks or [])
    if not tasks or len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks must be a non-empty list of distinct ManiSkill env ids, got {tasks!r}.")
    if cfg.get("base_checkpoint", None) is not None:
        raise ValueError("base_checkpoint is one policy for one task; it cannot be combined with tasks "
                         "(each task makes its own SFT baseline).")
    cfgs = {task: _task_config(cfg, task) for task in tasks}
    for task, task_cfg in cfgs.items():
        validate_oes_config(task_cfg)
        try:
            validate_config(task_cfg.sft)
        except ValueError as err:  # the task list set sft.env.env_id: say which entry
            raise ValueError(f"tasks: {task!r}: {err}") from None
    run_dir = Path(run_dir)
    if cfg.oes.get("resume", False) is True:
        started = [t for t in tasks if (run_dir / t / STATE_FILE).is_file()]
        if started:
            # a run stopped in one task: the tasks after it never began, and start fresh
            for task in tasks:
                if task not in started:
                    with open_dict(cfgs[task]):
                        cfgs[task].oes.resume = "auto"
    summaries = {task: run_online_es(task_cfg, run_dir=run_dir / task) for task, task_cfg in cfgs.items()}
    method = method_label(cfg.oes)

    lines = [f"{method} on {len(tasks)} tasks (one adapted policy per task), final success_once",
             f"{'task':22s}{'updates':>8s}{'baseline':>10s}{'95% CI':>18s}{method[:10]:>11s}{'95% CI':>18s}"]
    pooled = {}
    for name in ("baseline", "adapted"):
        k = sum(s["final"][name]["num_success_once"] for s in summaries.values() if name in s["final"])
        n = sum(s["final"][name]["num_episodes"] for s in summaries.values() if name in s["final"])
        if n:
            pooled[name] = {"num_success_once": k, "num_episodes": n, "success_once": k / n,
                            "success_once_ci": list(wilson_interval(k, n))}

    def cells(res):
        if not res:
            return f"{'-':>10s}{'-':>18s}"
        lo, hi = res["success_once_ci"]
        return f"{res['success_once']:10.3f}{f'[{lo:.3f}, {hi:.3f}]':>18s}"

    for task, s in summaries.items():
        lines.append(f"{task:22s}{s['updates']:8d}{cells(s['final'].get('baseline'))}"
                     f"{cells(s['final'].get('adapted'))}")
    lines.append(f"{'pooled':22s}{'':8s}{cells(pooled.get('baseline'))}{cells(pooled.get('adapted'))}")
    table = "\n".join(lines)
    plot = (_plot_tasks(summaries, run_dir / "tasks.png", method)
            if any(s["final"] for s in summaries.values()) else None)
    result = {"tasks": summaries, "pooled": pooled, "table": table, "plot": plot}
    (run_dir / "tasks_summary.json").write_text(json.dumps(result, indent=1, default=str))
    return result


def _plot_tasks(summaries: dict, path: Path, method: str = "Online-ES") -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(summaries)), 3.8))
    for i, (name, color, label) in enumerate((("baseline", "tab:gray", "SFT baseline (no updates)"),
                                              ("adapted", "tab:blue", method))):
        xs, ys, errs = [], [], [[], []]
        for j, s in enumerate(summaries.values()):
            res = s["final"].get(name)
            if res:
                xs.append(j + (i - 0.5) * 0.38)
                ys.append(res["success_once"])
                errs[0].append(res["success_once"] - res["success_once_ci"][0])
                errs[1].append(res["success_once_ci"][1] - res["success_once"])
        if not xs:
            continue  # e.g. eval.baseline=false: no bars, no legend entry
        bars = ax.bar(xs, ys, width=0.38, color=color, yerr=errs, capsize=4, label=label)
        ax.bar_label(bars, fmt="{:.3f}", padding=2, fontsize=7)  # the rate, above its interval
    ax.set_xticks(range(len(summaries)), list(summaries), fontsize=8)
    ax.set_ylabel("final success_once (95% Wilson CI)")
    # headroom above 1 for the labels and the legend, so neither covers a bar near 100%
    ax.set_ylim(0, 1.25)
    ax.set_yticks([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    ax.legend(loc="upper center", ncol=2, fontsize=8)
    ax.set_title(f"{method} per task")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)
