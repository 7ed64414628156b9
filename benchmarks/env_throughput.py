"""Env steps/s: (a) raw ManiSkill gym loop, (b) the TorchRL env, (c) env + TorchRL Collector.

Same task, same process, and the same physics: every run starts from the same scene and replays
the same pre-drawn uniform random action sequence (a policy that indexes a table), so the three
differ only in the stepping machinery. The rates count the simulator steps that ran
(:class:`~torchrl_oes.testing.SimStepCounter`): with ``--chunk-size H`` a chunk whose episode ends
inside it runs fewer than ``H`` (the rest is skipped, so (b) / (c) then replay the table with
those actions left out), and the Collector rounds its batch up to a multiple of the envs. They are interleaved over ``--repeats`` rounds and the
median of each is reported, with ratios to (a). Targets (issue 2): (c) within 1.10x of (a)'s time on the CPU sim; on a GPU with
1,024 envs, (c) at >= 90% of (a)'s throughput.

    python benchmarks/env_throughput.py                      # CPU sim, 1 env
    python benchmarks/env_throughput.py --num-envs 1024 --sim-backend physx_cuda   # GPU
"""
from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import mani_skill.envs  # noqa: F401
import torch
from torchrl.collectors import Collector
from tensordict.nn import TensorDictModuleBase

from torchrl.envs import TransformedEnv

from torchrl_oes.envs import ChunkedAction, ManiSkillEnv
from torchrl_oes.testing import SimStepCounter


def sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


class TablePolicy(TensorDictModuleBase):
    """Replays ``actions[t]`` (uniform random, pre-drawn) whatever the observation."""

    def __init__(self, actions: torch.Tensor, chunk_size: int | None = None):
        super().__init__()
        self.in_keys, self.out_keys = [], ["action"]
        self.actions = actions  # [T, num_envs, action_dim]
        self.chunk_size = chunk_size
        self.t = 0

    def forward(self, tensordict):
        if self.chunk_size is None:
            action = self.actions[self.t % len(self.actions)]
            self.t += 1
        else:  # the next H actions of the same table, as a chunk [num_envs, H, action_dim]
            idx = torch.arange(self.t, self.t + self.chunk_size) % len(self.actions)
            action = self.actions[idx].transpose(0, 1)
            self.t += self.chunk_size
        tensordict.set("action", action)
        return tensordict


def raw_loop(env, actions: torch.Tensor, steps: int, num_envs: int, device) -> float:
    env.reset(seed=0)
    sync(device)
    start = time.perf_counter()
    for t in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[t % len(actions)])
        done = terminated | truncated
        if done.any():
            if num_envs > 1:
                env.reset(options={"env_idx": done.nonzero().view(-1)})
            else:
                env.reset(seed=0)
    sync(device)
    return steps * num_envs / (time.perf_counter() - start)


def torchrl_rollout(env, counter: SimStepCounter, policy, steps: int) -> float:
    policy.t = 0
    env.reset()
    sync(env.device)
    before, start = counter.steps, time.perf_counter()
    env.rollout(steps // (policy.chunk_size or 1), policy, break_when_any_done=False)
    sync(env.device)
    return (counter.steps - before) / (time.perf_counter() - start)


def breakdown(env, counter: SimStepCounter, policy, steps: int) -> dict:
    """Where (b)'s time goes, per simulator step: ManiSkill's own ``step`` / ``reset``, the rest of
    :class:`ManiSkillWrapper` (action checks, output tensordict), and TorchRL's machinery around it
    (``EnvBase.step``, ``MultiAction``'s inner steps and ``step_mdp``, the rollout loop, and the
    table policy's own lookup). One separate rollout with timers on the instance (about 1 us per
    call), not one of the timed rounds (``main`` runs ``--repeats`` of them and reports medians). On CUDA each timer synchronizes first, so the sim's
    asynchronous work is charged to the sim."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    sim, clock = base._env, {"sim": 0.0, "wrapper": 0.0}

    def timed(obj, name, bucket):
        method = getattr(obj, name)

        def run(*args, **kwargs):
            sync(base.device)
            start = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                sync(base.device)
                clock[bucket] += time.perf_counter() - start
        setattr(obj, name, run)

    patched = [(sim, "step", "sim"), (sim, "reset", "sim"), (base, "_step", "wrapper"), (base, "_reset", "wrapper")]
    saved = [(obj, name, obj.__dict__.get(name)) for obj, name, _ in patched]  # SimStepCounter's sim.step
    try:
        for obj, name, bucket in patched:
            timed(obj, name, bucket)
        policy.t = 0
        env.reset()
        clock.update(sim=0.0, wrapper=0.0)
        before, start = counter.steps, time.perf_counter()
        env.rollout(steps // (policy.chunk_size or 1), policy, break_when_any_done=False)
        total = time.perf_counter() - start
    finally:
        for obj, name, own in saved:  # back to what was there: the class's method or SimStepCounter's
            if own is None:
                del obj.__dict__[name]
            else:
                obj.__dict__[name] = own
    n = counter.steps - before
    return {"sim": clock["sim"] / n, "wrapper": (clock["wrapper"] - clock["sim"]) / n,
            "torchrl": (total - clock["wrapper"]) / n, "total": total / n}


def collector_run(make_env, policy, steps: int) -> float:
    policy.t = 0
    env = make_env()
    counter = SimStepCounter(env)
    frames = steps * env.batch_size.numel()
    batches = 4
    chunk = policy.chunk_size or 1
    # frames count collector steps (chunks); the rate below is in env steps
    collector = Collector(env, policy, frames_per_batch=frames // (batches * chunk), total_frames=-1,
                          auto_register_policy_transforms=False)
    iterator = iter(collector)
    next(iterator)  # start-up (first reset, buffer allocation) is not throughput: not timed
    sync(env.device)
    before, start = counter.steps, time.perf_counter()
    for _ in range(batches):
        next(iterator)
    sync(env.device)
    rate = (counter.steps - before) / (time.perf_counter() - start)
    collector.shutdown()  # teardown (closes the env, ~0.2 s) is not timed either
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-id", default="PushCube-v1")
    parser.add_argument("--control-mode", default="pd_ee_delta_pos")
    parser.add_argument("--num-envs", type=int, default=1)
    parser.add_argument("--sim-backend", default="cpu")
    parser.add_argument("--steps", type=int, default=400, help="steps per measurement (per env)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--max-episode-steps", type=int, default=100)
    parser.add_argument("--chunk-size", type=int, default=None,
                        help="(b) and (c) execute H-action chunks through ChunkedAction (TorchRL MultiAction)")
    parser.add_argument("--breakdown", action="store_true",
                        help="also split (b)'s time per step into the simulator, ManiSkillWrapper and TorchRL")
    args = parser.parse_args()
    for name in ("num_envs", "repeats", "max_episode_steps") + (("chunk_size",) if args.chunk_size is not None else ()):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.num_envs > 1 and args.sim_backend in ("cpu", "physx_cpu"):
        parser.error("--num-envs > 1 needs the GPU sim (--sim-backend physx_cuda): the CPU sim runs one env per process")
    if args.steps < 4 * (args.chunk_size or 1):
        # (c) collects 4 batches of steps // (4 H) chunks: at least one chunk each
        parser.error(f"--steps ({args.steps}) must be >= 4 x --chunk-size ({args.chunk_size or 1}): (c) "
                     "collects 4 batches of at least one chunk")
    torch.set_num_threads(1)

    common = dict(
        num_envs=args.num_envs,
        sim_backend=args.sim_backend,
        control_mode=args.control_mode,
        max_episode_steps=args.max_episode_steps,
    )
    raw = gym.make(args.env_id, obs_mode="state", **common)
    device = raw.unwrapped.device
    action_dim = raw.unwrapped.single_action_space.shape[-1]
    def make_env():
        env = ManiSkillEnv(args.env_id, scenes=0, **common)  # the scene of reset(seed=0)
        if args.chunk_size:
            env = TransformedEnv(env, ChunkedAction(args.chunk_size))
        return env

    env = make_env()
    counter = SimStepCounter(env)
    generator = torch.Generator(device="cpu").manual_seed(0)
    actions = (torch.rand(args.steps, args.num_envs, action_dim, generator=generator) * 2 - 1).to(device)
    policy = TablePolicy(actions, args.chunk_size)
    # warm-up
    raw_loop(raw, actions, 20, args.num_envs, device)
    torchrl_rollout(env, counter, policy, 20)

    rates = {"a": [], "b": [], "c": []}
    for _ in range(args.repeats):
        rates["a"].append(raw_loop(raw, actions, args.steps, args.num_envs, device))
        rates["b"].append(torchrl_rollout(env, counter, policy, args.steps))
        rates["c"].append(collector_run(make_env, policy, args.steps))
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(f"{args.env_id} {args.control_mode} num_envs={args.num_envs} backend={args.sim_backend} "
          f"chunk_size={args.chunk_size} "
          f"device={device} steps={args.steps} repeats={args.repeats}")
    print(f"{'':28s}{'env steps/s':>12s}{'time ratio to (a)':>20s}{'throughput vs (a)':>20s}")
    names = {"a": "(a) raw ManiSkill loop", "b": "(b) TorchRL ManiSkillEnv", "c": "(c) env + Collector"}
    for key, name in names.items():
        print(f"{name:28s}{med[key]:12.1f}{med['a'] / med[key]:19.3f}x{med[key] / med['a']:19.1%}")
    if args.breakdown:
        parts = [breakdown(env, counter, policy, args.steps) for _ in range(args.repeats)]
        print("(b) per simulator step, median of", args.repeats, "rollouts (ms; share of the time):")
        for part, label in (("sim", "ManiSkill step / reset"), ("wrapper", "ManiSkillWrapper, the rest"),
                            ("torchrl", "TorchRL (EnvBase.step, step_mdp, rollout; MultiAction)"), ("total", "total")):
            value = statistics.median(p[part] for p in parts)
            share = statistics.median(p[part] / p["total"] for p in parts)
            print(f"  {label:56s}{value * 1e3:8.3f}{share:8.1%}")


if __name__ == "__main__":
    main()
