"""Policy cost vs env cost on the CPU sim, and SFT training speed, in one process.

Measured, interleaved over ``--repeats`` rounds (median reported):

(a) env: chunks of ``H`` random actions through the TorchRL ManiSkill env with
    ``ChunkedAction`` (the env the policy runs in), reported per simulator step that ran (a chunk
    whose episode ends inside it runs fewer than ``H``: :class:`~torchrl_oes.testing.SimStepCounter`);
(b) policy: one :class:`~torchrl_oes.modules.FlowMatchingActor` forward (``K`` Euler steps,
    latent sampled, no grad) for ``--num-envs`` observations, per chunk and per env step (chunk
    time over the steps a chunk ran in (a): ``H`` but for the chunks cut by an episode's end);
    the ratio to (a) is per env: a call of ``N`` rows serves ``N`` envs, so it is divided by ``N``;
(c) SFT: flow-matching BC steps/s (``FlowMatchingBCLoss`` + backward + Adam) at
    ``--batch-size`` on random data of the task's shapes.

Target (issue 3): the default MLP policy costs <= 20% of an env step, (b)/(a) <= 0.20.

    python benchmarks/policy_speed.py
    python benchmarks/policy_speed.py --net dit          # the small transformer instead
    python benchmarks/policy_speed.py --checkpoint outputs/.../actor.pt
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_oes.envs import make_maniskill_env
from torchrl_oes.modules import FlowMatchingActor, make_flow_actor
from torchrl_oes.objectives import FlowMatchingBCLoss
from torchrl_oes.testing import SimStepCounter


def time_env(env, counter: SimStepCounter, chunks: int, chunk_size: int, action_dim: int) -> tuple[float, float]:
    """Seconds per simulator step that ran, and steps per chunk, over ``chunks`` chunks with resets when done."""
    td = env.reset()
    before, start = counter.steps, time.perf_counter()
    for _ in range(chunks):
        td["action"] = torch.rand(*env.batch_size, chunk_size, action_dim) * 2 - 1
        _, td = env.step_and_maybe_reset(td)
    steps = counter.steps - before
    return (time.perf_counter() - start) / steps, steps / chunks


@torch.no_grad()
def time_policy(actor, obs: torch.Tensor, calls: int) -> float:
    """Seconds per policy call (one chunk for every row of ``obs``)."""
    td = TensorDict(observation=obs, batch_size=obs.shape[:1])
    with set_exploration_type(ExplorationType.RANDOM):
        actor(td.clone())  # warm-up
        start = time.perf_counter()
        for _ in range(calls):
            actor(td.clone())
    return (time.perf_counter() - start) / calls


def time_sft(actor, batch_size: int, steps: int) -> float:
    """SFT steps per second on random data."""
    loss_fn = FlowMatchingBCLoss(actor)
    optim = torch.optim.Adam(actor.action_expert.parameters(), lr=1e-4)
    obs_dim = actor.obs_shape[0]
    batch = TensorDict(
        observation=torch.randn(batch_size, obs_dim),
        action=torch.rand(batch_size, actor.chunk_size, actor.action_dim) * 2 - 1,
        action_is_pad=torch.zeros(batch_size, actor.chunk_size, dtype=torch.bool),
        batch_size=[batch_size],
    )
    actor.train()
    start = time.perf_counter()
    for _ in range(steps):
        loss = loss_fn(batch)["loss_flow"]
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()
    actor.eval()
    return steps / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-id", default="PushCube-v1")
    p.add_argument("--control-mode", default="pd_ee_delta_pos")
    p.add_argument("--chunk-size", type=int, default=8, help="H")
    p.add_argument("--num-steps", type=int, default=10, help="K, flow integration steps")
    p.add_argument("--net", choices=["mlp", "dit"], default="mlp")
    p.add_argument("--hidden", type=int, default=256, help="MLP width (the SFT recipe's default)")
    p.add_argument("--depth", type=int, default=3, help="MLP hidden layers")
    p.add_argument("--checkpoint", default=None, help="time this actor instead of a fresh one")
    p.add_argument("--num-envs", type=int, default=1, help="policy batch (rows per call)")
    p.add_argument("--batch-size", type=int, default=256, help="SFT batch size")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--chunks", type=int, default=40, help="env chunks per repeat")
    p.add_argument("--calls", type=int, default=200, help="policy calls per repeat")
    p.add_argument("--sft-steps", type=int, default=50, help="SFT steps per repeat")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the sim shares cores)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    if args.checkpoint:
        actor = FlowMatchingActor.load_checkpoint(args.checkpoint)
        extra = actor.checkpoint_extra
        args.env_id = extra.get("env_id", args.env_id)
        args.control_mode = extra.get("control_mode", args.control_mode)
        args.chunk_size, args.num_steps = actor.chunk_size, actor.num_steps
    env = make_maniskill_env(
        args.env_id, sim_backend="cpu", control_mode=args.control_mode,
        chunk_size=args.chunk_size, ignore_terminations=True, scenes="random", seed=0,
    )
    counter = SimStepCounter(env)
    obs_dim = env.observation_spec["observation"].shape[-1]
    action_dim = env.action_spec.shape[-1]
    if not args.checkpoint:
        kwargs = {"hidden": args.hidden, "depth": args.depth} if args.net == "mlp" else {}
        actor = make_flow_actor(obs_dim, action_dim, args.chunk_size, args.net,
                                num_steps=args.num_steps, **kwargs)
    actor.eval()
    obs = torch.randn(args.num_envs, obs_dim)
    n_params = sum(p.numel() for p in actor.action_expert.parameters())

    env_t, pol_t, sft_r = [], [], []
    for _ in range(args.repeats):
        seconds, steps_per_chunk = time_env(env, counter, args.chunks, args.chunk_size, action_dim)
        env_t.append(seconds)
        pol_t.append(time_policy(actor, obs, args.calls))
        sft_r.append(time_sft(actor, args.batch_size, args.sft_steps))
    env.close()
    env_step = statistics.median(env_t)
    chunk = statistics.median(pol_t)
    per_step = chunk / steps_per_chunk  # the same every repeat: the episodes are seeded and the horizon fixed
    # one call of --num-envs rows serves that many envs, each of which steps once per row: the
    # policy's share of an env step is its cost per row (the env timed in (a) is one CPU env)
    per_env = per_step / args.num_envs
    sft = statistics.median(sft_r)
    ratio = per_env / env_step
    print(f"{args.env_id} ({args.control_mode}), CPU sim, torch threads={args.threads}; policy "
          f"{type(actor.action_expert).__name__} ({n_params:,} params), H={args.chunk_size}, K={args.num_steps}, "
          f"batch {args.num_envs}; median of {args.repeats}")
    print(f"(a) env step:              {env_step * 1e3:8.3f} ms  ({1 / env_step:7.1f} steps/s)")
    print(f"(b) policy per chunk:      {chunk * 1e3:8.3f} ms")
    print(f"    policy per env step:   {per_step * 1e3:8.3f} ms  (chunk / {steps_per_chunk:.2f} steps a chunk ran)")
    if args.num_envs > 1:
        print(f"    ... per env (row):     {per_env * 1e3:8.3f} ms  (/ {args.num_envs} rows a call)")
    print(f"    ratio (b)/(a) per env: {ratio:8.3f}   target <= 0.20: "
          f"{'OK' if ratio <= 0.20 else 'OVER'}")
    print(f"(c) SFT training:          {sft:8.1f} steps/s at batch {args.batch_size} "
          f"({1e3 / sft:.2f} ms/step)")


if __name__ == "__main__":
    main()
