"""Online-ES update cost, and collection throughput with / without the perturbation transform.

Part 1 (target <= 1.10x): time and memory of one Online-ES update (OnlineESLoss on an Omega batch
+ backward + Adam step) against a minimal hand-written PyTorch version of the same update
(the Euler loop written out, the same loss formula), on the same batch, same process, interleaved.
Memory: the update's peak, the most bytes it holds at once above what was allocated before it
(CPU: the running sum of torch.profiler's memory events in time order, as the CPU allocator has no
peak counter; CUDA: torch.cuda.max_memory_allocated minus memory_allocated before the call).
Gradients are freed before each measured call, so neither side starts with them held.

Part 2: env steps/s of a TorchRL Collector over the chunked ManiSkill env with ActionScaling,
with and without TrajectoryPerturbation, same policy (an MLP FlowMatchingActor), same process.

    python benchmarks/oes_update.py                 # CPU defaults
    python benchmarks/oes_update.py --skip-collection --chunks 2000 --device cuda
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from torchrl_oes.modules import make_flow_actor
from torchrl_oes.objectives import OnlineESLoss
from torchrl_oes.testing import SimStepCounter


def omega_batch(actor, n_traj: int, chunks: int, sigma: float, device) -> TensorDict:
    obs = torch.randn(chunks, actor.obs_shape[0], device=device)
    td = TensorDict({"observation": obs}, batch_size=[chunks], device=device)
    with torch.no_grad():
        actor(td)
    td["next", "action_executed"] = td["action"] + sigma * torch.randn_like(td["action"])
    traj = torch.arange(chunks, device=device) * n_traj // chunks
    td["collector", "traj_ids"] = traj
    td["feedback"] = torch.where(traj % 5 == 0, -1.0, 1.0)
    return td


def handwritten_update(actor, optim, td, n_traj: int) -> None:
    """The same update in plain PyTorch: Euler loop, J·‖τ̂ − π(o, z)‖² summed, / |Ω|."""
    obs = (td["observation"] - actor.obs_loc) / actor.obs_scale
    z = td["flow_noise"]
    a = z
    dt = 1.0 / actor.num_steps
    v = actor.action_expert
    for k in range(actor.num_steps):
        t = torch.full((z.shape[0],), k * dt, dtype=z.dtype, device=z.device)
        a = a + dt * v(a, t, obs)
    target = td["next", "action_executed"]
    loss = (td["feedback"] * (target - a).pow(2).sum((-2, -1))).sum() / n_traj
    optim.zero_grad()
    loss.backward()
    optim.step()


def library_update(loss_fn, optim, td) -> None:
    out = loss_fn(td)
    optim.zero_grad()
    out["loss_oes"].backward()
    optim.step()


def timed(fn, device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - start


def peak_cpu_bytes(fn) -> int:
    """The most CPU bytes ``fn`` holds at once above its start: the running sum of the profiler's
    ``[memory]`` events (allocations +, frees -) in time order."""
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = sorted((e for e in prof.profiler.kineto_results.events()
                     if e.name() == "[memory]" and e.device_type() == DeviceType.CPU), key=lambda e: e.start_ns())
    held = peak = 0
    for event in events:
        held += event.nbytes()
        peak = max(peak, held)
    return peak


def peak_cuda_bytes(fn) -> int:
    """The most CUDA bytes ``fn`` holds at once above what was allocated before it."""
    torch.cuda.synchronize()
    before = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    fn()
    torch.cuda.synchronize()
    return torch.cuda.max_memory_allocated() - before


def update_benchmark(args) -> None:
    device = torch.device(args.device)
    torch.manual_seed(0)
    actor = make_flow_actor(args.obs_dim, args.action_dim, args.chunk_size).to(device)
    td = omega_batch(actor, args.omega, args.chunks, 0.05, device)
    # same initial weights for both updates; each has its own copy and optimizer
    import copy

    ref = copy.deepcopy(actor)
    loss_fn = OnlineESLoss(actor)
    lib_opt = torch.optim.Adam([p for p in loss_fn.parameters() if p.requires_grad], lr=1e-5)
    ref_opt = torch.optim.Adam(ref.action_expert.parameters(), lr=1e-5)
    lib = lambda: library_update(loss_fn, lib_opt, td)  # noqa: E731
    hand = lambda: handwritten_update(ref, ref_opt, td, args.omega)  # noqa: E731
    for _ in range(3):
        lib(), hand()
    t_lib, t_hand = [], []
    for _ in range(args.repeats):
        t_lib.append(timed(lib, device))
        t_hand.append(timed(hand, device))
    m_lib, m_hand = statistics.median(t_lib), statistics.median(t_hand)
    print(f"Online-ES update: {args.chunks} chunks of [{args.chunk_size}, {args.action_dim}], "
          f"|Omega|={args.omega}, K={actor.num_steps}, MLP, device={device}, {args.repeats} repeats")
    print(f"  hand-written PyTorch : {m_hand * 1e3:8.2f} ms / update")
    print(f"  OnlineESLoss         : {m_lib * 1e3:8.2f} ms / update   ratio {m_lib / m_hand:.3f}x")
    peak = peak_cuda_bytes if device.type == "cuda" else peak_cpu_bytes
    peaks = []
    for fn, optim in ((hand, ref_opt), (lib, lib_opt)):
        optim.zero_grad(set_to_none=True)  # no gradients held before the call
        peaks.append(peak(fn))
    where = "torch.cuda peak" if device.type == "cuda" else "torch.profiler, CPU allocator"
    print(f"  peak memory / update : hand-written {peaks[0] / 2**20:.2f} MiB, OnlineESLoss "
          f"{peaks[1] / 2**20:.2f} MiB   ratio {peaks[1] / max(peaks[0], 1):.3f}x ({where}, above what "
          "was held before)")


def collection_benchmark(args) -> None:
    from torchrl.collectors import Collector

    from torchrl_oes.evaluation import make_policy_env
    from torchrl_oes.transforms import TrajectoryPerturbation

    env0 = make_policy_env(make_flow_actor(35, 4, args.chunk_size), "PushCube-v1", num_envs=1,
                           scenes=0, ignore_terminations=False, max_episode_steps=100)
    obs_dim = env0.observation_spec["observation"].shape[-1]
    env0.close()
    actor = make_flow_actor(obs_dim, 4, args.chunk_size)

    def make(perturbed: bool):
        env = make_policy_env(actor, "PushCube-v1", num_envs=1, scenes=0,
                              ignore_terminations=False, max_episode_steps=100)
        if perturbed:
            env.append_transform(TrajectoryPerturbation(0.05, seed=0))
        return env

    def rate(perturbed: bool) -> float:
        env = make(perturbed)
        counter = SimStepCounter(env)  # the steps that ran (a chunk cut by its episode's end runs fewer)
        collector = Collector(env, actor, frames_per_batch=args.collect_chunks // 4,
                              total_frames=-1, auto_register_policy_transforms=False)
        batches = iter(collector)
        next(batches)  # the first reset, buffer allocation and policy call: not timed (as env_throughput)
        steps0, start = counter.steps, time.perf_counter()
        for _ in range(4):
            next(batches)
        elapsed = time.perf_counter() - start
        collector.shutdown()
        return (counter.steps - steps0) / elapsed

    rates = {False: [], True: []}
    for _ in range(args.collect_repeats):
        for perturbed in (False, True):
            rates[perturbed].append(rate(perturbed))
    base, pert = statistics.median(rates[False]), statistics.median(rates[True])
    print(f"Collection (PushCube-v1, CPU sim, 1 env, H={args.chunk_size}, MLP actor): "
          f"without perturbation {base:.1f} env steps/s, with {pert:.1f} "
          f"({pert / base:.1%} of the throughput)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--obs-dim", type=int, default=35)
    parser.add_argument("--action-dim", type=int, default=4)
    parser.add_argument("--chunk-size", type=int, default=8)
    parser.add_argument("--chunks", type=int, default=120, help="chunks in Omega (10 episodes x ~12)")
    parser.add_argument("--omega", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--collect-chunks", type=int, default=80)
    parser.add_argument("--collect-repeats", type=int, default=3)
    parser.add_argument("--skip-collection", action="store_true")
    args = parser.parse_args()
    if args.chunks < args.omega:
        parser.error(f"--chunks ({args.chunks}) must be >= --omega ({args.omega}): every trajectory needs a chunk")
    if args.collect_chunks < 4:
        parser.error(f"--collect-chunks must be >= 4 (four collector batches), got {args.collect_chunks}")
    torch.set_num_threads(1)
    update_benchmark(args)
    if not args.skip_collection:
        collection_benchmark(args)


if __name__ == "__main__":
    main()
