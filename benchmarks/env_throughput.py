"""Env steps/s: (a) raw ManiSkill gym loop, (b) the TorchRL env, (c) env + TorchRL Collector.

Same task, same random policy (uniform actions drawn with torch each step), same process; the
three are interleaved over ``--repeats`` rounds and the median of each is reported, with
ratios to (a). Targets (issue 2): (c) within 1.10x of (a)'s time on the CPU sim; on a GPU with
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
from torchrl.envs.utils import RandomPolicy

from torchrl_oes.envs import ManiSkillEnv


def sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def raw_loop(env, steps: int, num_envs: int, action_dim: int, device) -> float:
    env.reset(seed=0)
    sync(device)
    start = time.perf_counter()
    for _ in range(steps):
        action = torch.rand(num_envs, action_dim, device=device) * 2 - 1
        _, _, terminated, truncated, _ = env.step(action)
        done = terminated | truncated
        if done.any():
            env.reset(options={"env_idx": done.nonzero().view(-1)} if num_envs > 1 else None)
    sync(device)
    return steps * num_envs / (time.perf_counter() - start)


def torchrl_rollout(env, policy, steps: int) -> float:
    env.reset()
    sync(env.device)
    start = time.perf_counter()
    env.rollout(steps, policy, break_when_any_done=False)
    sync(env.device)
    return steps * env.batch_size.numel() / (time.perf_counter() - start)


def collector_run(make_env, policy, steps: int) -> float:
    env = make_env()
    frames = steps * env.batch_size.numel()
    batches = 4
    collector = Collector(env, policy, frames_per_batch=frames // batches, total_frames=-1)
    start = time.perf_counter()
    for i, _ in enumerate(collector):
        if i + 1 == batches:
            break
    sync(env.device)
    rate = frames / (time.perf_counter() - start)
    collector.shutdown()  # teardown (closes the env, ~0.2 s) is not throughput: not timed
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
    args = parser.parse_args()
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
        return ManiSkillEnv(args.env_id, scenes="random", **common)

    env = make_env()
    policy = RandomPolicy(env.action_spec)
    # warm-up
    raw_loop(raw, 20, args.num_envs, action_dim, device)
    torchrl_rollout(env, policy, 20)

    rates = {"a": [], "b": [], "c": []}
    for _ in range(args.repeats):
        rates["a"].append(raw_loop(raw, args.steps, args.num_envs, action_dim, device))
        rates["b"].append(torchrl_rollout(env, policy, args.steps))
        rates["c"].append(collector_run(make_env, policy, args.steps))
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(f"{args.env_id} {args.control_mode} num_envs={args.num_envs} backend={args.sim_backend} "
          f"device={device} steps={args.steps} repeats={args.repeats}")
    print(f"{'':28s}{'env steps/s':>12s}{'time ratio to (a)':>20s}{'throughput vs (a)':>20s}")
    names = {"a": "(a) raw ManiSkill loop", "b": "(b) TorchRL ManiSkillEnv", "c": "(c) env + Collector"}
    for key, name in names.items():
        print(f"{name:28s}{med[key]:12.1f}{med['a'] / med[key]:19.3f}x{med[key] / med['a']:19.1%}")


if __name__ == "__main__":
    main()
