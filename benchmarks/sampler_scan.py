"""SuccessRatioSampler bookkeeping while Ω fills: the quick check against a full scan per call.

The recipe calls ``rb.can_sample()`` after every collector batch. A full scan walks every stored
trajectory in Python, so with |Ω| = 2,500 (≈ 3,300 episodes, ≈ 36,000 chunks per update) it
grows to tens of milliseconds per batch, next to ≈ 0.25 s of CPU-sim stepping per batch
(py-spy on the recipe: ≈ 12% of the wall time halfway through an update). While Ω clearly can't
fill, ``can_sample`` answers from a vectorized check instead (the same answers: see
``tests/test_success_ratio_sampler.py``). This replays a synthetic collector stream (2 env rows,
8 chunks per batch, episodes of 1-20 chunks, 61% successes, the pool's rate) through two
samplers, one with the quick check and one that always scans, in the same process, and prints
the time per call and the ratio.

    python benchmarks/sampler_scan.py                  # |Ω| = 2,500, 2 updates
    python benchmarks/sampler_scan.py --omega 400 --updates 4
"""
from __future__ import annotations

import argparse
import random
import time

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_oes.data import SuccessRatioSampler


def stream(rows: int, batch_chunks: int, p_success: float, seed: int):
    """Collector-like batches: each row runs an episode of 1-20 chunks, then starts the next."""
    rng = random.Random(seed)
    current = list(range(rows))
    left = [rng.randint(1, 20) for _ in range(rows)]
    next_id = rows
    per_row = batch_chunks // rows
    while True:
        ids, done, success = [], [], []
        for r in range(rows):
            for _ in range(per_row):
                left[r] -= 1
                end = left[r] == 0
                ids.append(current[r])
                done.append(end)
                success.append(end and rng.random() < p_success)
                if end:
                    current[r], next_id = next_id, next_id + 1
                    left[r] = rng.randint(1, 20)
        n = len(ids)
        yield TensorDict({
            "collector": {"traj_ids": torch.tensor(ids)},
            "next": {"done": torch.tensor(done)[:, None], "success": torch.tensor(success)[:, None]},
            "observation": torch.zeros(n, 9),
        }, batch_size=[n])


def run(quick: bool, omega: int, updates: int, seed: int) -> tuple[float, int, list]:
    sampler = SuccessRatioSampler(omega, 0.8, max_episodes_without_fill=None)
    if not quick:
        sampler._cannot_fill_yet = lambda storage: False
    # sized as the recipe sizes it: num_envs * chunks per episode * (omega + 4) * 4
    rb = ReplayBuffer(storage=LazyTensorStorage(2 * 13 * (omega + 4) * 4), sampler=sampler, batch_size=omega)
    spent, calls, omegas = 0.0, 0, []
    for batch in stream(2, 8, 0.61, seed):
        rb.extend(batch)
        t0 = time.perf_counter()
        ready = rb.can_sample()
        spent += time.perf_counter() - t0
        calls += 1
        if ready:
            omegas.append(rb.sample()["collector", "traj_ids"].unique().tolist())
            sampler.update_policy_version()
            if len(omegas) == updates:
                return spent, calls, omegas
    raise AssertionError("unreachable")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--omega", type=int, default=2500)
    parser.add_argument("--updates", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    full_s, calls, full_omegas = run(False, args.omega, args.updates, args.seed)
    quick_s, quick_calls, quick_omegas = run(True, args.omega, args.updates, args.seed)
    assert quick_calls == calls and quick_omegas == full_omegas, "the quick check changed an answer"
    print(f"|Omega| = {args.omega}, {args.updates} updates, {calls} can_sample calls (one per batch), "
          "same Omegas from both")
    print(f"{'sampler':28s}{'total s':>10s}{'ms per call':>14s}")
    print(f"{'full scan at every call':28s}{full_s:10.2f}{1e3 * full_s / calls:14.2f}")
    print(f"{'quick check (default)':28s}{quick_s:10.2f}{1e3 * quick_s / calls:14.2f}")
    print(f"ratio quick / full: {quick_s / full_s:.3f}")


if __name__ == "__main__":
    main()
