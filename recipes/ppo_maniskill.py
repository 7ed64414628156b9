"""PPO on ManiSkill for the flow policy: the RL baseline of Online-ES (same policy, same SFT start).

Reads top to bottom: config -> SFT baseline (cached) -> FlowSDEActor on its weights (a
log-likelihood for the chunk) + critic V(o) -> envs (chunked ManiSkill env + ActionScaling; one env
step = one chunk) -> Collector -> GAE over chunk steps -> ClipPPOLoss (TorchRL's, unchanged) ->
Adam -> loop (collect, advantages, epochs of minibatches) -> evaluation as in Online-ES.

    python recipes/ppo_maniskill.py        # embedded default (recipes/config/ppo_maniskill.yaml)
    python recipes/ppo_maniskill.py ppo.iterations=200 env.reward_mode=normalized_dense

Bootstrapping: an episode that ends by success is ``terminated`` (V(next) = 0); one that hits the
time limit is ``truncated`` only, and GAE bootstraps it with V(next observation) (TorchRL's GAE
reads ``("next", "terminated")`` for the bootstrap and ``("next", "done")`` for the trace cut).
"""
from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from torchrl_oes.rl import validate_rl_common


def validate_ppo_config(cfg: DictConfig) -> None:
    """Checks the `ppo` / `sde` / `env` / `eval` sections; one clear error before any work starts."""
    validate_rl_common(cfg)  # env / eval / logger first: the checks below read env.num_envs
    ppo, env = cfg.ppo, cfg.env
    for name in ("iterations", "chunks_per_iteration", "epochs", "minibatch_size"):
        value = ppo[name]
        if not (isinstance(value, int) and value >= 1):
            raise ValueError(f"ppo.{name} must be an int >= 1, got {value!r}.")
    if ppo.chunks_per_iteration % env.num_envs:
        raise ValueError(
            f"ppo.chunks_per_iteration={ppo.chunks_per_iteration} must be a multiple of "
            f"env.num_envs={env.num_envs} (>= 1)."
        )
    if not (0 < float(ppo.gamma) <= 1 and 0 <= float(ppo.lmbda) <= 1):
        raise ValueError(f"ppo.gamma must lie in (0, 1] and ppo.lmbda in [0, 1], got "
                         f"{ppo.gamma!r}, {ppo.lmbda!r}.")
    if not float(ppo.clip_epsilon) > 0 or not float(ppo.actor_lr) > 0 or not float(ppo.critic_lr) > 0:
        raise ValueError("ppo.clip_epsilon, ppo.actor_lr and ppo.critic_lr must be > 0.")


def run_ppo(cfg: DictConfig, *, run_dir: str | Path, overwrite: bool = False) -> dict:
    """Runs the PPO job described by ``cfg``; returns the summary (also in ``run_dir/summary.json``)."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers import SamplerWithoutReplacement
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE
    from torchrl_oes.rl import (
        RunRecorder, claim_run_dir, budget_bar, clipped_policy_epochs, reseed_after_sft, make_critic, make_optimizer, make_sde_actor,
        make_train_env, scenes_from_cfg,
    )
    from torchrl_oes.sft import load_sft_baseline, validate_config

    validate_ppo_config(cfg)
    validate_config(cfg.sft)
    run_dir = Path(run_dir)
    claim_run_dir(run_dir, "PPO", overwrite=overwrite)  # before any work: a finished run stays
    run_dir.mkdir(parents=True, exist_ok=True)
    ppo, env_cfg = cfg.ppo, cfg.env
    torch.manual_seed(int(ppo.seed))

    # ---- 1. models: the SFT flow policy (cached), its SDE sampler (same weights), a critic
    actor, sft_path, device = load_sft_baseline(cfg.sft, run_dir=run_dir / "sft", sim_backend=env_cfg.sim_backend,
                                                 overwrite=True)
    reseed_after_sft(int(ppo.seed), sft_path)  # a baseline trained here just now reseeded torch
    policy = make_sde_actor(actor, cfg.sde).to(device)
    critic = make_critic(actor, hidden=int(ppo.critic_hidden), depth=int(ppo.critic_depth)).to(device)

    # ---- 2. envs: training env (episodes end at first success) and the evaluation bookkeeping
    scenes = scenes_from_cfg(env_cfg)
    # before the env: a bad logger setting fails with nothing to close
    recorder = RunRecorder(cfg, run_dir, actor, method="PPO",
                           eval_policy=actor if cfg.eval.policy == "ode" else policy)
    env = make_train_env(actor, cfg.sft.env, env_cfg, scenes=scenes, seed=int(ppo.seed))
    try:  # the setup below may fail (a bad setting, the first evaluation): the env's workers must go too
        # ---- 3. collector, on-policy buffer, advantages, loss, optimizer
        frames = int(ppo.chunks_per_iteration)
        collector = Collector(env, policy, frames_per_batch=frames, total_frames=-1,
                              auto_register_policy_transforms=False)
        rb = ReplayBuffer(storage=LazyTensorStorage(frames, device=device), sampler=SamplerWithoutReplacement(),
                          batch_size=int(ppo.minibatch_size))
        advantage = GAE(gamma=float(ppo.gamma), lmbda=float(ppo.lmbda), value_network=critic,
                        average_gae=False)
        entropy_bonus = bool(cfg.sde.learn_sigma) and float(ppo.entropy_coeff) > 0
        loss_fn = ClipPPOLoss(
            policy, critic, clip_epsilon=float(ppo.clip_epsilon), entropy_bonus=entropy_bonus,
            entropy_coeff=float(ppo.entropy_coeff), critic_coeff=float(ppo.critic_coeff),
            loss_critic_type=str(ppo.loss_critic_type), normalize_advantage=bool(ppo.normalize_advantage),
        )
        optim = make_optimizer(policy.parameters(), critic.parameters(), ppo)
        params = [p for group in optim.param_groups for p in group["params"]]
        minibatches = -(-frames // int(ppo.minibatch_size))

        # ---- 4. loop: collect a batch of chunks, GAE, epochs of ClipPPOLoss steps, evaluate
        if recorder.curve_scheduled:  # eval.every or eval.every_chunks
            recorder.eval_point(0, chunks=0, episodes_run=0)
        updates, episodes_run, successes_run, chunks = 0, 0, 0, 0
        bar, advance = budget_bar("PPO", int(ppo.iterations), ppo.max_chunks, chunks_per_iteration=frames,
                                  disable=not cfg.logger.progress)
        recorder.keep_policy_at_points(actor, policy, sft_path)  # a crash later keeps the last point's policy
        recorder.start_training()
    except BaseException:
        env.close(raise_if_closed=False)  # workers not started yet: nothing to close, keep the error
        raise
    try:
        for iteration, data in enumerate(collector, start=1):
            t0 = time.perf_counter()
            chunks += data.numel()
            done = data["next", "done"].squeeze(-1)
            episodes = int(done.sum())
            successes = int((done & data["next", "success"].squeeze(-1)).sum())
            episodes_run, successes_run = episodes_run + episodes, successes_run + successes
            with torch.no_grad():
                advantage(data)  # [num_envs, T]: time is the last batch dim
            rb.empty()
            rb.extend(data.reshape(-1))
            row, steps, first_ratio, stopped_early = clipped_policy_epochs(
                loss_fn, rb, optim, params, epochs=ppo.epochs, minibatches=minibatches,
                grad_clip=ppo.grad_clip, target_kl=ppo.target_kl,
            )
            updates += steps
            collector.update_policy_weights_()
            row.update(iteration=iteration, updates=updates, chunks=chunks, episodes=episodes_run,
                       first_mean_ratio=first_ratio, kl_stop=stopped_early, batch_episodes=episodes,
                       batch_success_rate=successes / episodes if episodes else float("nan"),
                       reward_per_chunk=float(data["next", "reward"].mean()),
                       sigma_mean=float(policy.sigma.detach().mean()),
                       update_s=time.perf_counter() - t0)
            recorder.record(row, iteration, {
                "loss/objective": row["loss_objective"], "loss/critic": row.get("loss_critic", 0.0),
                "train/kl_approx": row["kl_approx"], "train/clip_fraction": row["clip_fraction"],
                "train/mean_ratio": row["mean_ratio"], "train/episodes": episodes_run,
                "train/chunks": chunks, "train/success_rate": row["batch_success_rate"]
                if episodes else 0.0, "train/reward_per_chunk": row["reward_per_chunk"],
                "train/sigma": row["sigma_mean"],
                "train/explained_variance": row.get("explained_variance", 0.0)})
            advance(data.numel())
            bar.set_postfix(it=iteration, eps=episodes_run, succ=successes_run, kl=f"{row['kl_approx']:.3f}")
            last = iteration >= int(ppo.iterations) or (
                ppo.max_chunks is not None and chunks >= int(ppo.max_chunks)
            )
            recorder.maybe_eval(iteration, chunks=chunks, episodes_run=episodes_run, last=last)
            if last:
                break
    finally:
        recorder.stop_training()  # the teardown below is not training
        bar.close()
        collector.shutdown()

    # ---- 5. final before/after evaluation (same seed, same scenes), checkpoint, summary
    ckpt = recorder.save_actor(actor, policy, sft_path)
    torch.save(critic.state_dict(), run_dir / "ppo_critic.pt")
    return recorder.finish(updates=len(recorder.stats), chunks=chunks, episodes_run=episodes_run,
                           checkpoint=ckpt, sft_path=sft_path,
                           extra={"gradient_steps": updates, "train_successes": successes_run})


@hydra.main(config_path="config", config_name="ppo_maniskill", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    run_dir = Path(cfg.run_dir or hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    summary = run_ppo(cfg, run_dir=run_dir)
    print(summary["table"])
    print(f"curve: {summary['plot']}\nlogs and checkpoint: {run_dir}")


if __name__ == "__main__":
    main()
