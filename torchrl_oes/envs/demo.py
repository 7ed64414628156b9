"""A ManiSkill env driven by a TorchRL Collector: ``python -m torchrl_oes.envs.demo``.

Builds ``PushCube-v1`` on the CPU sim (or the GPU sim when CUDA is available), executes random
action chunks through TorchRL's Collector and prints what came back.
"""
from __future__ import annotations

import argparse
import time

import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import RandomPolicy, check_env_specs
from tqdm import tqdm

from torchrl_oes.envs import make_maniskill_env


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env-id", default="PushCube-v1")
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--chunk-size", type=int, default=8)
    parser.add_argument("--frames", type=int, default=64, help="chunks to collect in total")
    args = parser.parse_args(argv)

    env = make_maniskill_env(
        args.env_id, num_envs=args.num_envs, chunk_size=args.chunk_size, parallel=False,
        control_mode="pd_ee_delta_pos", max_episode_steps=40, scenes={"mode": "pool", "num_scenes": 5},
        seed=0,
    )
    check_env_specs(env)
    print(env)
    collector = Collector(
        env, RandomPolicy(env.action_spec), frames_per_batch=4 * args.num_envs, total_frames=args.frames
    )
    start, episodes, successes, chunks = time.perf_counter(), 0, 0, 0
    for batch in tqdm(collector, desc="collecting", total=-(-args.frames // (4 * args.num_envs))):
        chunks += batch.numel()
        done = batch["next", "done"].squeeze(-1)
        episodes += int(done.sum())
        successes += int(batch["next", "success"].squeeze(-1)[done].sum())
    elapsed = time.perf_counter() - start
    collector.shutdown()
    steps = chunks * args.chunk_size  # at most: a chunk whose episode ends inside it runs fewer actions
    print(f"{chunks} chunks = at most {steps} env steps in {elapsed:.1f}s (<= {steps / elapsed:.0f} steps/s; "
          f"benchmarks/env_throughput.py counts them exactly); {episodes} episodes ended, {successes} "
          "successful (random policy).")
    print("batch keys:", sorted(str(k) for k in batch.keys(True, True)))


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
