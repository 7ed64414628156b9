"""Online-ES on a ManiSkill task in a plain TorchRL loop: the recipe's core, in one page.

``recipes/oes_maniskill.py`` is the full job (demos, SFT, evaluation curves, logging, resume,
checkpoints, several tasks). This script is the part to copy when the policy or the loop is
your own: a ManiSkill env for TorchRL, a flow-matching action-chunk policy, and the three
Online-ES drop-ins with TorchRL's ``Collector`` and ``ReplayBuffer``, plus the step check::

    ManiSkill env (chunked, batch [N]) -> ActionScaling -> TrajectoryPerturbation  (executes τ + ε)
    Collector -> ReplayBuffer(SuccessRatioSampler)  (Ω: |Ω| whole episodes, |S| > 2|F|)
    OnlineESLoss  (1/|Ω| Σ J ‖τ + ε − π_θ(o, z)‖², the chunk regenerated from the stored z)

Run (the checkpoint: any ``FlowMatchingActor.save_checkpoint`` file whose ``extra`` names
``env_id`` and ``control_mode``, e.g. the ``actor.pt`` that ``python recipes/sft_maniskill.py``
writes and caches under ``~/.cache/torchrl_oes/sft/``)::

    python examples/online_es_maniskill.py --checkpoint ~/.cache/torchrl_oes/sft/*/actor.pt

The defaults are the main recipe's (fixed scene 1000, 2 envs, |Ω| = 400 at 8:2, σ = 0.02, Adam
1e-4, 4 updates, the regression onto ``τ + ε``, the step check at 2 standard errors, seed 0), and
so are the seeds: it makes the same episodes and the same weights as
``python recipes/oes_maniskill.py base_checkpoint=CKPT`` (checked, ParallelEnv here against the
recipe's ``env.parallel=false``, by
``tests/test_oes_recipe.py::test_the_maniskill_example_trains_as_the_recipe_does``). The
unperturbed success before and after is measured on the same evaluation episodes (seed 123:
the same scene, initial states and latents for both policies), executed as trained (chunks
clipped to ``[-1, 1]`` normalized).
"""
from __future__ import annotations

import argparse

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_oes.data import SuccessRatioSampler
from torchrl_oes.envs import make_maniskill_env
from torchrl_oes.evaluation import add_action_scaling, evaluate_policy, make_policy_env
from torchrl_oes.modules import FlowMatchingActor
from torchrl_oes.objectives import OnlineESLoss
from torchrl_oes.online_es import JudgeWindow, SuccessStepCheck
from torchrl_oes.transforms import TrajectoryPerturbation


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, help="a FlowMatchingActor checkpoint (e.g. an SFT actor.pt)")
    p.add_argument("--updates", type=int, default=4)
    p.add_argument("--omega", type=int, default=400, help="|Ω|: whole episodes per update")
    p.add_argument("--success-fraction", type=float, default=0.8, help="S share of Ω (|S| > 2|F| is enforced)")
    p.add_argument("--max-episodes-without-fill", type=int, default=3000,
                   help="stop with an error when Ω has not filled after this many episodes")
    p.add_argument("--sigma", type=float, default=0.02, help="perturbation std, normalized action units")
    p.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate")
    p.add_argument("--step-check-z", type=float, default=2.0, help="<= 0 turns the step check off")
    p.add_argument("--judge-window", choices=["finished", "cohort"], default="finished",
                   help="which finished episodes judge a policy (oes.judge_window): cohort for many batched envs")
    p.add_argument("--scene", type=int, default=1000, help="the fixed scene's seed")
    p.add_argument("--max-episode-steps", type=int, default=100)
    p.add_argument("--num-envs", type=int, default=2, help="CPU sim: workers; GPU sim: one batched env")
    p.add_argument("--serial", action="store_true", help="CPU sim: SerialEnv (one process) instead of ParallelEnv")
    p.add_argument("--sim-backend", default="auto", help="auto (GPU sim when CUDA works), cpu or physx_cuda")
    p.add_argument("--eval-episodes", type=int, default=400, help="0: no evaluation")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="save the adapted policy here (FlowMatchingActor checkpoint)")
    return p.parse_args(argv)


def evaluate(actor, args, env_id: str, control_mode: str):
    """Unperturbed success of ``actor`` on ``--eval-episodes`` seeded episodes (a fresh env each
    time: ManiSkill's CPU sim carries solver state across the episodes of a reused env); ``None``
    with ``--eval-episodes 0``. The evaluation samples under ``torch.random.fork_rng``: it leaves
    the training's random draws as they were."""
    if args.eval_episodes <= 0:
        return None
    env = make_policy_env(actor, env_id, num_envs=args.num_envs, scenes=args.scene, control_mode=control_mode,
                          max_episode_steps=args.max_episode_steps, sim_backend=args.sim_backend,
                          parallel=not args.serial, clip_actions=(-1.0, 1.0))
    try:
        return evaluate_policy(actor, env, num_episodes=args.eval_episodes, seed=123, progress=False)
    finally:
        env.close()


def main(argv=None) -> dict:
    args = parse_args(argv)
    actor = FlowMatchingActor.load_checkpoint(args.checkpoint)
    extra = actor.checkpoint_extra
    env_id, control_mode = extra["env_id"], extra["control_mode"]
    before = evaluate(actor, args, env_id, control_mode)

    torch.manual_seed(args.seed)  # the policy's latents z (seeded where the recipe seeds them)
    # the rollout env: episodes end at their first success (J from "success" at the last step)
    env = make_maniskill_env(env_id, num_envs=args.num_envs, chunk_size=actor.chunk_size, scenes=args.scene,
                             control_mode=control_mode, max_episode_steps=args.max_episode_steps,
                             sim_backend=args.sim_backend, parallel=not args.serial)
    env = add_action_scaling(env, actor)  # the policy's normalized chunks -> env units (TorchRL ActionScaling)
    perturbation = TrajectoryPerturbation(args.sigma, seed=args.seed)
    env.append_transform(perturbation)
    env.set_seed(args.seed)  # scene draws (TorchRL does not pass set_seed to transforms: ε is seeded above)

    sampler = SuccessRatioSampler(args.omega, args.success_fraction,
                                  max_episodes_without_fill=args.max_episodes_without_fill)
    chunks_per_episode = -(-args.max_episode_steps // actor.chunk_size)
    rb = ReplayBuffer(storage=LazyTensorStorage(args.num_envs * chunks_per_episode * (args.omega + 4) * 4),
                      sampler=sampler, batch_size=args.omega)
    loss_fn = OnlineESLoss(actor)
    loss_fn.set_keys(executed_action=("next", perturbation.perturbed_key))  # regress onto τ + ε
    params = [p for p in loss_fn.parameters() if p.requires_grad]  # the action expert only
    optim = torch.optim.Adam(params, lr=args.lr)
    check = SuccessStepCheck(params, z=args.step_check_z) if args.step_check_z > 0 else None
    collector = Collector(env, actor, frames_per_batch=args.num_envs * max(1, chunks_per_episode // 3),
                          total_frames=-1, auto_register_policy_transforms=False)

    # the episodes that judge the current policy: all finished since the last Ω ("finished", the recipe's
    # default), or only those begun after its update ("cohort", for many batched envs)
    window = JudgeWindow(args.judge_window)
    updates, episodes, successes, stats = 0, 0, 0, []
    try:
        for batch in collector:
            flat = batch.reshape(-1)
            done = flat["next", "done"].reshape(-1)
            episodes += int(done.sum())
            successes += int(flat["next", "success"].reshape(-1)[done].sum())
            window.observe(flat)
            rb.extend(flat)
            while updates < args.updates and window.pending[0] > 0 and rb.can_sample() and window.judgeable():
                omega = rb.sample()
                # the episodes finished since the last Ω measured the current policy: judge the last step
                n_new, s_new = window.take()
                if check is not None and check.judge(s_new, n_new) != "accept":
                    sampler.discard_stored()  # shortened / reverted: measure the new point first
                    window.policy_changed()
                    collector.update_policy_weights_()
                    continue
                if check is not None:
                    check.before_step()
                out = loss_fn(omega)
                optim.zero_grad()
                out["loss_oes"].backward()
                optim.step()
                if check is not None:
                    check.after_step()
                sampler.update_policy_version()  # on-policy: what is stored now is the old policy's
                window.policy_changed()
                collector.update_policy_weights_()
                updates += 1
                stats.append({"update": updates, "judged_episodes": n_new, "judged_successes": s_new,
                              "loss_oes": out["loss_oes"].item(), "drift": float(out["drift"])})
                print(f"update {updates}: online success {s_new / max(n_new, 1):.3f} ({n_new} episodes), "
                      f"Ω {int(out['num_success'])} S / {int(out['num_failure'])} F, "
                      f"loss {out['loss_oes'].item():.4g}, drift {float(out['drift']):.1e}")
            if updates >= args.updates:
                break
    finally:
        collector.shutdown()  # closes a batched env (ParallelEnv) with it
        env.close(raise_if_closed=False)

    if args.out:  # loadable like the input: FlowMatchingActor.load_checkpoint / the evaluation CLI
        actor.save_checkpoint(args.out, extra={**extra, "oes_updates": updates, "base_checkpoint": args.checkpoint})
    after = evaluate(actor, args, env_id, control_mode)
    for name, r in (("base policy", before), (f"after {updates} updates", after)):
        if r is None:
            continue
        lo, hi = r.success_once_ci
        print(f"{name:>18}: success_once {r.success_once:.3f} [{lo:.3f}, {hi:.3f}] (n = {r.num_episodes})")
    print(f"training episodes: {episodes}")
    return {"before": before, "after": after, "updates": updates, "episodes": episodes, "stats": stats,
            "actor": actor}


if __name__ == "__main__":
    main()
