"""GRPO on ManiSkill for the flow policy: the critic-free RL baseline of Online-ES.

Reads top to bottom: config -> SFT baseline (cached) -> FlowSDEActor on its weights (a
log-likelihood for the chunk) -> envs (chunked ManiSkill env + ActionScaling, a scene schedule
that resets G consecutive episodes to the same scene) -> ClipPPOLoss without a critic ->
Adam -> loop (G rollouts per scene, episode return, advantage normalized within the group and
broadcast to the episode's chunks, epochs of minibatches) -> evaluation as in Online-ES.

    python recipes/grpo_maniskill.py       # embedded default (recipes/config/grpo_maniskill.yaml)
    python recipes/grpo_maniskill.py grpo.iterations=100 env.scenes.mode=pool

GRPO (`DeepSeekMath <https://arxiv.org/abs/2402.03300>`_) for an action-chunk policy: a group is
``G`` episodes from the same initial scene (the "prompt"); the advantage of every chunk of an
episode is ``(R - mean_group) / std_group`` of the episode returns. TorchRL's ``ClipPPOLoss``
reads a precomputed ``"advantage"`` entry and then needs no critic, so it is used as is
(``normalize_advantage=False``: the group normalization is the only one). The loss averages over
chunks (token-level, as DAPO, not each episode over its own length as DeepSeekMath): training
episodes end at their first success, so a failed episode (it runs to the time limit) has more chunks
and weighs more than a success of the same |advantage|. Groups whose returns are all equal have
advantage 0 and still fill minibatch slots (no dynamic sampling). There is no KL term to the
reference policy (β = 0).
"""
from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from torchrl_oes.rl import validate_rl_common


def validate_grpo_config(cfg: DictConfig) -> None:
    """Checks the `grpo` / `sde` / `env` / `eval` sections; one clear error before any work starts."""
    validate_rl_common(cfg)  # env / eval / logger first: the checks below read env.num_envs
    grpo, env = cfg.grpo, cfg.env
    for name in ("iterations", "group_size", "groups_per_iteration", "epochs", "minibatch_size"):
        value = grpo[name]
        if not (isinstance(value, int) and value >= 1):
            raise ValueError(f"grpo.{name} must be an int >= 1, got {value!r}.")
    if grpo.group_size < 2:
        raise ValueError(f"grpo.group_size must be >= 2 (advantages are relative to the group), "
                         f"got {grpo.group_size}.")
    n, g = int(env.num_envs), int(grpo.group_size)
    if (g * int(grpo.groups_per_iteration)) % n or (g % n and n % g):
        raise ValueError(
            f"env.num_envs={env.num_envs} must divide group_size * groups_per_iteration = "
            f"{g * int(grpo.groups_per_iteration)}, and group_size={g} and num_envs must divide one "
            "another (each reset round then covers whole groups or a whole fraction of one)."
        )
    if not float(grpo.clip_epsilon) > 0 or not float(grpo.actor_lr) > 0:
        raise ValueError("grpo.clip_epsilon and grpo.actor_lr must be > 0.")


def run_grpo(cfg: DictConfig, *, run_dir: str | Path, overwrite: bool = False) -> dict:
    """Runs the GRPO job described by ``cfg``; returns the summary (also in ``run_dir/summary.json``)."""
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers import SamplerWithoutReplacement
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.objectives import ClipPPOLoss
    from torchrl_oes.rl import (
        RunRecorder, claim_run_dir, budget_bar, clipped_policy_epochs, reseed_after_sft, episode_returns, group_ids_for_rollout,
        group_normalized_advantages,
        group_scene_config, make_optimizer, make_sde_actor, make_train_env, scenes_from_cfg,
        valid_steps,
    )
    from torchrl_oes.sft import load_sft_baseline, validate_config

    validate_grpo_config(cfg)
    validate_config(cfg.sft)
    run_dir = Path(run_dir)
    claim_run_dir(run_dir, "GRPO", overwrite=overwrite)  # before any work: a finished run stays
    run_dir.mkdir(parents=True, exist_ok=True)
    grpo, env_cfg = cfg.grpo, cfg.env
    torch.manual_seed(int(grpo.seed))
    G, num_envs = int(grpo.group_size), int(env_cfg.num_envs)

    # ---- 1. models: the SFT flow policy (cached) and its SDE sampler (same weights); no critic
    actor, sft_path, device = load_sft_baseline(cfg.sft, run_dir=run_dir / "sft", sim_backend=env_cfg.sim_backend,
                                                 overwrite=True)
    reseed_after_sft(int(grpo.seed), sft_path)  # a baseline trained here just now reseeded torch
    policy = make_sde_actor(actor, cfg.sde).to(device)

    # ---- 2. envs: G consecutive episodes per scene (training), evaluation as Online-ES
    scenes = scenes_from_cfg(env_cfg)
    group_scenes = group_scene_config(
        scenes, G, num_groups=int(grpo.iterations) * int(grpo.groups_per_iteration),
        seed=int(grpo.seed),
    )
    # before the env: a bad logger setting fails with nothing to close
    recorder = RunRecorder(cfg, run_dir, actor, method="GRPO",
                           eval_policy=actor if cfg.eval.policy == "ode" else policy)
    env = make_train_env(actor, cfg.sft.env, env_cfg, scenes=group_scenes, seed=int(grpo.seed))
    try:  # the setup below may fail (a bad setting, the first evaluation): the env's workers must go too
        # ---- 3. loss (ClipPPOLoss, no critic: the advantage is precomputed), buffer, optimizer
        entropy_bonus = bool(cfg.sde.learn_sigma) and float(grpo.entropy_coeff) > 0
        loss_fn = ClipPPOLoss(policy, None, clip_epsilon=float(grpo.clip_epsilon),
                              entropy_bonus=entropy_bonus, entropy_coeff=float(grpo.entropy_coeff),
                              normalize_advantage=False)
        optim = make_optimizer(policy.parameters(), [], grpo)
        params = [p for group in optim.param_groups for p in group["params"]]
        episode_chunks = -(-int(env_cfg.max_episode_steps) // actor.chunk_size)
        rounds = G * int(grpo.groups_per_iteration) // num_envs  # one episode per env row per round

        def collect_groups(reset_index: int) -> tuple[TensorDict, dict]:
            """``rounds`` synchronous rounds (every row runs one episode); chunks with advantages."""
            chunks, returns, groups, seeds, successes = [], [], [], [], []
            for r in range(rounds):
                # RANDOM as a TorchRL collector would: a caller's DETERMINISTIC context would give
                # every episode of a group the same chunks (all advantages 0)
                with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                    data = env.rollout(episode_chunks + 1, policy, break_when_any_done=False,
                                       break_when_all_done=True, auto_reset=True)
                valid = valid_steps(data)
                if not data["next", "done"][:, -1].all():
                    raise RuntimeError("a GRPO rollout ended before every episode was done.")
                returns.append(episode_returns(data, valid))
                groups.append(group_ids_for_rollout(num_envs, reset_index + r, G))
                seeds.append(data["scene_seed"][:, 0].reshape(-1))
                successes.append((data["next", "success"].reshape(*data.shape[:2], -1).any(-1)
                                  & valid).any(1))
                chunks.append((data, valid))
            returns_t, groups_t, seeds_t = torch.cat(returns), torch.cat(groups), torch.cat(seeds)
            no_signal = 0  # groups whose returns are all equal: advantage 0, no gradient
            for g in torch.unique(groups_t):
                members = groups_t == g
                if torch.unique(seeds_t[members]).numel() != 1:
                    raise RuntimeError(f"GRPO group {int(g)} spans several scenes: {seeds_t[members]}.")
                no_signal += int(torch.unique(returns_t[members]).numel() == 1)
            adv = group_normalized_advantages(returns_t, groups_t, eps=float(grpo.adv_eps))
            flat, offset = [], 0
            for data, valid in chunks:
                rows = data.shape[0]
                data.set("advantage", adv[offset:offset + rows].view(rows, 1, 1).expand(*data.shape, 1)
                         .to(data["next", "reward"].dtype).clone())
                flat.append(data[valid])
                offset += rows
            batch = torch.cat(flat)
            info = {"episodes": int(returns_t.numel()), "successes": int(torch.cat(successes).sum()),
                    "return_mean": float(returns_t.mean()),
                    "groups": int(torch.unique(groups_t).numel()), "groups_without_signal": no_signal,
                    "scene_seeds": sorted({int(s) for s in seeds_t})}
            return batch, info

        # ---- 4. loop: G rollouts per scene, group-normalized advantages, epochs of ClipPPOLoss steps
        if recorder.curve_scheduled:  # eval.every or eval.every_chunks
            recorder.eval_point(0, chunks=0, episodes_run=0)
        updates, episodes_run, successes_run, chunks_run, resets = 0, 0, 0, 0, 0
        bar, advance = budget_bar("GRPO", int(grpo.iterations), grpo.max_chunks, disable=not cfg.logger.progress)
        recorder.keep_policy_at_points(actor, policy, sft_path)  # a crash later keeps the last point's policy
        recorder.start_training()
    except BaseException:
        env.close(raise_if_closed=False)  # workers not started yet: nothing to close, keep the error
        raise
    try:
        for iteration in range(1, int(grpo.iterations) + 1):
            t0 = time.perf_counter()
            batch, info = collect_groups(resets)
            resets += rounds
            chunks_run += batch.numel()
            episodes_run += info["episodes"]
            successes_run += info["successes"]
            t_collect = time.perf_counter() - t0
            rb = ReplayBuffer(storage=LazyTensorStorage(batch.numel(), device=device),
                              sampler=SamplerWithoutReplacement(),
                              batch_size=min(int(grpo.minibatch_size), batch.numel()))
            rb.extend(batch)
            minibatches = -(-batch.numel() // int(grpo.minibatch_size))
            row, steps, first_ratio, stopped_early = clipped_policy_epochs(
                loss_fn, rb, optim, params, epochs=grpo.epochs, minibatches=minibatches,
                grad_clip=grpo.grad_clip, target_kl=grpo.target_kl,
            )
            updates += steps
            row.update(iteration=iteration, updates=updates, chunks=chunks_run,
                       episodes=episodes_run, first_mean_ratio=first_ratio, kl_stop=stopped_early,
                       batch_success_rate=info["successes"] / info["episodes"],
                       batch_return_mean=info["return_mean"], groups=info["groups"],
                       groups_without_signal=info["groups_without_signal"],
                       scene_seeds=info["scene_seeds"], sigma_mean=float(policy.sigma.detach().mean()),
                       collect_s=t_collect, update_s=time.perf_counter() - t0 - t_collect)
            recorder.record(row, iteration, {
                "loss/objective": row["loss_objective"], "train/kl_approx": row["kl_approx"],
                "train/clip_fraction": row["clip_fraction"], "train/mean_ratio": row["mean_ratio"],
                "train/episodes": episodes_run, "train/chunks": chunks_run,
                "train/success_rate": row["batch_success_rate"],
                "train/return_mean": row["batch_return_mean"],
                "train/groups_without_signal": row["groups_without_signal"],
                "train/sigma": row["sigma_mean"]})
            advance(batch.numel())
            bar.set_postfix(it=iteration, eps=episodes_run, succ=successes_run, kl=f"{row['kl_approx']:.3f}")
            last = iteration == int(grpo.iterations) or (
                grpo.max_chunks is not None and chunks_run >= int(grpo.max_chunks)
            )
            recorder.maybe_eval(iteration, chunks=chunks_run, episodes_run=episodes_run, last=last)
            if last:
                break
    finally:
        recorder.stop_training()  # the teardown below is not training
        bar.close()
        env.close()

    # ---- 5. final before/after evaluation (same seed, same scenes), checkpoint, summary
    ckpt = recorder.save_actor(actor, policy, sft_path)
    return recorder.finish(updates=len(recorder.stats), chunks=chunks_run, episodes_run=episodes_run,
                           checkpoint=ckpt, sft_path=sft_path,
                           extra={"gradient_steps": updates, "train_successes": successes_run})


@hydra.main(config_path="config", config_name="grpo_maniskill", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    run_dir = Path(cfg.run_dir or hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    summary = run_grpo(cfg, run_dir=run_dir)
    print(summary["table"])
    print(f"curve: {summary['plot']}\nlogs and checkpoint: {run_dir}")


if __name__ == "__main__":
    main()
