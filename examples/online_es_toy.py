"""Online-ES in a plain TorchRL loop, on a simulator-free toy task (seconds on a CPU).

The three drop-ins of ``torchrl_oes`` with TorchRL's own ``Collector`` and ``ReplayBuffer``:

* :class:`~torchrl_oes.transforms.TrajectoryPerturbation` executes ``τ̂ = τ + ε`` and records
  ``τ``, ``ε`` and ``τ̂`` in the collected data;
* :class:`~torchrl_oes.data.SuccessRatioSampler` hands out Ω, ``|Ω|`` whole finished
  trajectories with ``|S| > 2|F|``, nearly on-policy (its default ``max_staleness=1`` drops
  episodes more than one update old; the previous policy's left-overs may still fill Ω:
  ``max_staleness=0`` or ``in_flight_only=True`` keep them out);
* :class:`~torchrl_oes.objectives.OnlineESLoss` regresses the chunk regenerated from the stored
  latent ``z`` onto ``τ̂``, weighted by ``J`` (+1 success / -1 failure).

The task (:class:`~torchrl_oes.testing.ToyChunkEnv`, ``task="match"``): a black box that the
policy never sees. An episode is one chunk of 4 actions in 2 dimensions, and it succeeds when
the executed chunk lands within ``radius`` of a target chunk. The policy
(:class:`~torchrl_oes.testing.ToyChunkPolicy`) is linear in the observation and the latent ``z``,
and starts off short of the target, so about half the episodes succeed. Replace the env with
``torchrl_oes.envs.make_maniskill_env(...)`` and the policy with a ``FlowMatchingActor`` for the
real thing (``recipes/oes_maniskill.py`` does exactly that, with evaluation, logging and resume).

Run::

    python examples/online_es_toy.py                 # 30 updates, |Ω| = 20 (about 10 s)
    python examples/online_es_toy.py --updates 0     # the no-update control, same evaluation

It prints the unperturbed success (``TrajectoryPerturbation.disabled()``) before and after, with
95% Wilson intervals, on the same evaluation episodes.
"""
from __future__ import annotations

import argparse

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import TransformedEnv

from torchrl_oes.data import SuccessRatioSampler
from torchrl_oes.evaluation import wilson_interval
from torchrl_oes.objectives import OnlineESLoss
from torchrl_oes.testing import ToyChunkEnv, ToyChunkPolicy
from torchrl_oes.transforms import TrajectoryPerturbation

H, A = 4, 2  # chunk length, action size


def make_env(num_envs: int, sigma: float, seed: int) -> tuple[TransformedEnv, TrajectoryPerturbation]:
    perturbation = TrajectoryPerturbation(sigma=sigma, seed=seed)
    env = TransformedEnv(ToyChunkEnv(batch_size=(num_envs,), chunk_size=H, action_dim=A, task="match",
                                     max_chunks=1, radius=0.45), perturbation)  # target: 0.5 everywhere
    env.set_seed(seed)
    return env, perturbation


def make_policy(seed: int) -> ToyChunkPolicy:
    torch.manual_seed(seed)
    policy = ToyChunkPolicy(A, H, A, noise_scale=0.1, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        policy.action_expert.bias.fill_(0.38)  # short of the target (0.5): a mediocre base policy
    return policy


@torch.no_grad()
def success_rate(policy, episodes: int, seed: int) -> tuple[int, int]:
    """Unperturbed successes over ``episodes`` episodes of a fresh env seeded with ``seed``."""
    env, perturbation = make_env(episodes, sigma=1.0, seed=seed)  # seeded: the same initial states
    training_generator = policy.generator
    policy.generator = torch.Generator().manual_seed(seed)  # and the same latents z for every policy
    try:
        with perturbation.disabled():
            td = env.rollout(4, policy, break_when_all_done=True, break_when_any_done=False)
    finally:
        policy.generator = training_generator
    successes = td["next", "success"].reshape(episodes, -1).any(-1)
    return int(successes.sum()), episodes


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--updates", type=int, default=30, help="Online-ES updates (0: the no-update control)")
    p.add_argument("--omega", type=int, default=20, help="|Ω|, trajectories per update")
    p.add_argument("--sigma", type=float, default=0.1, help="perturbation std, in action units")
    p.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--eval-episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    policy = make_policy(args.seed)
    before = success_rate(policy, args.eval_episodes, seed=10_000 + args.seed)

    env, perturbation = make_env(args.num_envs, args.sigma, args.seed)
    sampler = SuccessRatioSampler(num_trajectories=args.omega, success_fraction=0.8)
    rb = ReplayBuffer(storage=LazyTensorStorage(100_000), sampler=sampler, batch_size=args.omega)
    loss_fn = OnlineESLoss(policy)  # J = +1 / -1 from the episode's success, broadcast to its chunks
    optim = torch.optim.Adam(loss_fn.parameters(), lr=args.lr)
    collector = Collector(env, policy, frames_per_batch=4 * args.num_envs, total_frames=-1,
                          auto_register_policy_transforms=False)
    updates, episodes = 0, 0
    try:
        for batch in collector if args.updates > 0 else ():
            flat = batch.reshape(-1)
            episodes += int(flat["next", "done"].sum())
            rb.extend(flat)
            while updates < args.updates and rb.can_sample():
                out = loss_fn(rb.sample())
                optim.zero_grad()
                out["loss_oes"].backward()
                optim.step()
                sampler.update_policy_version()  # what is stored now belongs to the old policy (kept one update)
                perturbation.step_schedule()
                collector.update_policy_weights_()
                updates += 1
            if updates >= args.updates:
                break
    finally:
        collector.shutdown()

    after = success_rate(policy, args.eval_episodes, seed=10_000 + args.seed)
    for name, (s, n) in (("before", before), (f"after {updates} updates", after)):
        lo, hi = wilson_interval(s, n)
        print(f"success {name:>18}: {s / n:.3f} [{lo:.3f}, {hi:.3f}]  (n = {n})")
    print(f"training episodes: {episodes}")
    return {"before": before, "after": after, "updates": updates, "episodes": episodes}


if __name__ == "__main__":
    main()
