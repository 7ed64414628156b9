"""SFT-only vs Online-ES vs PPO vs GRPO on the same flow policy, in one run.

Every method starts from the same SFT checkpoint (one ``sft`` config, so one cache entry of
:func:`torchrl_oes.sft.load_or_train_sft`), trains on the same scenes (a fixed scene and the
50-scene pool) with the same env-step budget (chunk steps; one chunk = ``H`` env steps) for each
seed, and is evaluated the same way: the deterministic flow policy with the fine-tuned weights,
with :func:`~torchrl_oes.evaluation.evaluate_policy` at eval seed ``eval_seed + seed``, which
the SFT baseline ("SFT-only") gets too.

Outputs, under ``--out``: ``results.json`` (every run's summary and the aggregates), a printed
table (``table.txt``): final ``success_once`` pooled over seeds with its 95% Wilson interval and
the per-seed values, and the env steps / training wall time to ``--target`` success (the first
evaluation point at or above it; median over the seeds that reached it, "not reached" otherwise);
``compare.png``: success vs env steps and vs training wall clock, one row per scene setting.

    python benchmarks/compare.py                       # small default (see below)
    python benchmarks/compare.py --seeds 0 1 2 --scenes fixed pool --budget-chunks 6000 \\
        --eval-episodes 50 --final-episodes 200         # bigger: the recipes' default budget
    python benchmarks/compare.py --methods ppo grpo --scenes fixed --seeds 0   # a subset
    python benchmarks/compare.py --sft train.steps=4000 demos.num_demos=40     # another SFT start

Budget: PPO gets whole iterations of about ``ppo.chunks_per_iteration`` chunks that fit the budget;
GRPO stops after the iteration that reaches it (``grpo.max_chunks``: overshoot < one iteration of
``G * groups_per_iteration`` episodes); Online-ES stops at the first collector batch that reaches
it (``oes.max_chunks``: overshoot < one batch). All three evaluate each time another
``budget // evals`` chunks were collected (``eval.every_chunks``; Online-ES after the update at
which that happens). The chunks each run used are in the
table. Curve points carry the chunks and training wall time at which they were taken (older
Online-ES summaries without them get estimates, marked ``≈``).

The default: 3 seeds x 2 scene settings x 3 methods, ``--budget-chunks 600`` (4800 env steps),
curve points at 0, 300 and 600 chunks of 16 episodes per policy, a final 40 per policy. Run end
to end on 2 CPU cores (with a 1-core job beside it): 25.5 min, ~80 s per run (docs/experiments.md, "The four-way comparison"). At
this budget Online-ES gets ~4 updates and PPO / GRPO 4-5 iterations, and 40 episodes give
intervals of +-0.1 around 0.8: scale ``--budget-chunks`` and the episode counts up for conclusive
numbers (the Online-ES recipe's default is ~8,000 chunks).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = ROOT / "recipes" / "config"
METHODS = {"oes": "Online-ES", "ppo": "PPO", "grpo": "GRPO"}


def _recipe(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _compose(config_name: str, overrides: list[str]):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name=config_name, overrides=overrides)


def run_config(method: str, args, *, seed: int, scenes: str, run_dir: Path):
    """The Hydra config of one run: the recipe's defaults + the comparison's shared settings."""
    budget, evals = int(args.budget_chunks), max(1, int(args.evals))
    common = [
        f"env.num_envs={args.num_envs}", f"env.parallel={str(args.parallel).lower()}",
        f"env.scenes.mode={scenes}", f"eval.episodes={args.eval_episodes}",
        f"eval.final_episodes={args.final_episodes}", f"eval.num_envs={args.eval_num_envs}",
        f"eval.seed={args.eval_seed + seed}", "logger.backend=csv",
        f"logger.progress={str(args.progress).lower()}", f"run_dir={run_dir}",
        *[f"sft.{o}" for o in args.sft],
    ]
    if method == "oes":
        from torchrl_oes.online_es import SMALL_OMEGA_OVERRIDES

        # the comparison's measured setting (|Omega| = 10): the recipe's large-Omega default
        # would not fill one Omega within the default chunk budget
        common = [*SMALL_OMEGA_OVERRIDES, *common]
        cfg = _compose("oes_maniskill", common + list(args.oes))  # read what the budget needs
        # the chunk budget ends the loop (oes.max_chunks); num_updates is only an upper bound
        # (every update needs >= omega_size episodes); the curve is spaced in chunks, as PPO's
        # and GRPO's are (before 2026-12-24 it was spaced for the updates that episodes of the
        # full horizon would allow: episodes end at the first success, so it had more points)
        extra = [f"oes.seed={seed}", f"oes.num_updates={max(1, budget // int(cfg.oes.omega_size))}",
                 f"oes.max_chunks={budget}", f"eval.every_chunks={max(1, budget // evals)}"]
        return _compose("oes_maniskill", common + extra + list(args.oes))
    if method == "ppo":
        cfg = _compose("ppo_maniskill", common + list(args.ppo))
        # whole iterations that fit the budget: about chunks_per_iteration each, a multiple of
        # num_envs, iterations * chunks_per_iteration <= budget
        iterations = max(1, round(budget / int(cfg.ppo.chunks_per_iteration)))
        n = int(args.num_envs)
        per_iter = max(n, budget // iterations // n * n)
        extra = [f"ppo.seed={seed}", f"ppo.iterations={iterations}",
                 f"ppo.chunks_per_iteration={per_iter}", f"ppo.max_chunks={budget}",
                 f"eval.every_chunks={max(1, budget // evals)}"]
        return _compose("ppo_maniskill", common + extra + list(args.ppo))
    if method == "grpo":
        extra = [f"grpo.seed={seed}", f"grpo.iterations={budget}", f"grpo.max_chunks={budget}",
                 f"eval.every_chunks={max(1, budget // evals)}"]
        return _compose("grpo_maniskill", common + extra + list(args.grpo))
    raise ValueError(f"unknown method {method!r}; choose from {sorted(METHODS)}.")


def run_one(method: str, cfg, run_dir: Path) -> dict:
    if method == "oes":
        from torchrl_oes.online_es import run_online_es

        return run_online_es(cfg, run_dir=run_dir, overwrite=True)  # a rerun with the same --out replaces it
    if method == "ppo":
        return _recipe("ppo_maniskill").run_ppo(cfg, run_dir=run_dir, overwrite=True)
    return _recipe("grpo_maniskill").run_grpo(cfg, run_dir=run_dir, overwrite=True)


def curve_xy(summary: dict) -> tuple[list[dict], bool]:
    """Curve points with ``chunks`` and ``train_s``; estimated (second value True) when absent.

    The Online-ES loop records the update index only: chunks at update ``u`` are estimated as
    ``total_chunks * episodes(u) / total_episodes`` and the wall time as ``train_s * u / updates``.
    """
    curve = summary.get("curve", [])
    if all("chunks" in p and "train_s" in p for p in curve):
        return curve, False
    episodes_at = {0: 0}
    for row in summary.get("train_stats", []):
        episodes_at[int(row["update"])] = int(row.get("episodes", 0))
    total_eps = max(1, int(summary.get("episodes", 0)))
    updates = max(1, int(summary.get("updates", 0)))
    train_s = float(summary.get("time", {}).get("train_s", 0.0))
    if curve and int(curve[0]["update"]) == 0:
        # run_online_es subtracts its update-0 evaluation (which ran before its training clock
        # started) from train_s; add it back (its two evaluations' wall times)
        train_s += sum(float(curve[0][k].get("wall_time_s", 0.0)) for k in ("adapted", "baseline"))
    out = []
    for p in curve:
        u = int(p["update"])
        eps = episodes_at.get(u, summary.get("episodes", 0) if u >= updates else 0)
        out.append({**p, "chunks": round(summary.get("chunks", 0) * eps / total_eps),
                    "train_s": train_s * min(u, updates) / updates})
    return out, True


def sft_fingerprint(path: str | Path) -> str:
    """A hash of a checkpoint's weights and normalization (same start = same fingerprint)."""
    from torchrl_oes.sft import weights_fingerprint

    return weights_fingerprint(torch.load(path, map_location="cpu", weights_only=True)["state_dict"])


def _wilson(k: int, n: int) -> tuple[float, float]:
    from torchrl_oes.evaluation import wilson_interval

    return wilson_interval(k, n)


def seed_interval(rates: list[float]) -> tuple[float, float] | None:
    """95% Student-t interval of the mean over training seeds, clipped to [0, 1] (``None`` with
    fewer than 2)."""
    if len(rates) < 2:
        return None
    from scipy.stats import t

    mean, half = statistics.mean(rates), t.ppf(0.975, len(rates) - 1) * statistics.stdev(rates) / len(rates) ** 0.5
    return max(0.0, mean - half), min(1.0, mean + half)  # a rate: clipped to [0, 1]


def aggregate(runs: dict, target: float, chunk_size: int) -> dict:
    """Per (scenes, method): pooled final success + CI, per-seed values, time to ``target``."""
    out: dict = {}
    for scenes, by_method in runs.items():
        for method, by_seed in by_method.items():
            finals, reach_chunks, reach_s, chunks_used, estimated = [], [], [], [], False
            for summary in by_seed.values():
                res = summary["final"]["baseline" if method == "sft" else "adapted"]
                finals.append((res["num_success_once"], res["num_episodes"]))
                if method == "sft":
                    continue
                chunks_used.append(int(summary.get("chunks", 0)))
                curve, est = curve_xy(summary)
                estimated |= est
                # the first point after training started (update 0 is the SFT policy itself)
                hit = next((p for p in curve
                            if p["update"] > 0 and p["adapted"]["success_once"] >= target), None)
                if hit is not None:
                    reach_chunks.append(hit["chunks"])
                    reach_s.append(hit["train_s"])
            k, n = sum(f[0] for f in finals), sum(f[1] for f in finals)
            per_seed = [f[0] / f[1] for f in finals if f[1]]
            out.setdefault(scenes, {})[method] = {
                "success_once": k / n if n else float("nan"), "ci": _wilson(k, n) if n else None,
                # a training seed is one draw of the method: its spread is the method's, which the
                # pooled Wilson interval (evaluation noise only) leaves out. SFT-only is one policy.
                "seed_ci": None if method == "sft" else seed_interval(per_seed),
                "per_seed": per_seed, "episodes": n,
                "reached": len(reach_chunks), "seeds": len(finals),
                "env_steps_to_target": statistics.median(reach_chunks) * chunk_size if reach_chunks else None,
                "train_s_to_target": statistics.median(reach_s) if reach_s else None,
                "chunks_used": chunks_used, "x_estimated": estimated,
            }
    return out


def format_table(agg: dict, target: float, budget: int, chunk_size: int) -> str:
    lines = [f"budget: {budget} chunk steps (<= {budget * chunk_size} env steps) per run; "
             f"success_once pooled over seeds (95% Wilson CI: evaluation noise only; 'over seeds': "
             "95% t-interval of the per-seed mean, the training seeds' spread too); time to "
             f"{target:.0%} = first evaluation point after update 0 at or above it (median over the "
             "seeds that reached it)"]
    head = (f"{'scenes':8s}{'method':11s}{'success':>9s}{'95% CI':>17s}{'over seeds':>18s}  {'per seed':22s}"
            f"{'env steps to target':>21s}{'train s to target':>19s}{'chunks used':>16s}")
    lines.append(head)
    names = {"sft": "SFT-only", **METHODS}
    for scenes, by_method in agg.items():
        for method, a in by_method.items():
            ci = f"[{a['ci'][0]:.3f}, {a['ci'][1]:.3f}]" if a["ci"] else "-"
            spread = a.get("seed_ci")
            over = f"[{spread[0]:.3f}, {spread[1]:.3f}]" if spread else "-"
            seeds = " ".join(f"{v:.2f}" for v in a["per_seed"])
            if method == "sft":
                steps = secs = "(no training)"
                used = "-"
            elif a["reached"]:
                mark = "≈" if a["x_estimated"] else ""
                tag = f" ({a['reached']}/{a['seeds']})" if a["reached"] < a["seeds"] else ""
                steps = f"{mark}{a['env_steps_to_target']:.0f}{tag}"
                secs = f"{mark}{a['train_s_to_target']:.0f}{tag}"
                used = ",".join(str(c) for c in a["chunks_used"])
            else:
                steps = secs = "not reached"
                used = ",".join(str(c) for c in a["chunks_used"])
            lines.append(f"{scenes:8s}{names[method]:11s}{a['success_once']:9.3f}{ci:>17s}{over:>18s}  "
                         f"{seeds:22s}{steps:>21s}{secs:>19s}{used:>16s}")
    if any(a["x_estimated"] for m in agg.values() for a in m.values()):
        lines.append("≈: Online-ES curve points carry the update index only; env steps / wall "
                     "time estimated from its per-update episode counts (see the module docstring).")
    return "\n".join(lines)


def plot(runs: dict, path: Path, chunk_size: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"oes": "tab:blue", "ppo": "tab:orange", "grpo": "tab:green"}
    rows = list(runs)
    fig, axes = plt.subplots(len(rows), 2, figsize=(11, 3.8 * len(rows)), squeeze=False)
    for r, scenes in enumerate(rows):
        sft_rates = [s["final"]["baseline"]["success_once"]
                     for m, by_seed in runs[scenes].items() if m == "sft" for s in by_seed.values()]
        for c, (x_key, label) in enumerate((("chunks", "env steps"), ("train_s", "training wall clock (s)"))):
            ax = axes[r][c]
            for method, by_seed in runs[scenes].items():
                if method == "sft":
                    continue
                for i, summary in enumerate(by_seed.values()):
                    curve, _ = curve_xy(summary)
                    xs = [p[x_key] * (chunk_size if x_key == "chunks" else 1) for p in curve]
                    ys = [p["adapted"]["success_once"] for p in curve]
                    ax.plot(xs, ys, marker="o", ms=3, color=colors[method], alpha=0.8,
                            label=METHODS[method] if i == 0 else None)
            if sft_rates:
                ax.axhline(statistics.mean(sft_rates), color="tab:gray", ls="--", label="SFT-only")
            ax.set_xlabel(label)
            ax.set_ylabel("success_once")
            ax.set_ylim(-0.02, 1.02)
            ax.set_title(f"{scenes} scene(s)")
            ax.grid(alpha=0.3)
            ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--scenes", nargs="+", default=["fixed", "pool"], choices=["fixed", "pool", "random"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--budget-chunks", type=int, default=600, help="chunk steps per run (all methods)")
    p.add_argument("--evals", type=int, default=2, help="evaluation points along the budget (besides 0)")
    p.add_argument("--eval-episodes", type=int, default=16, help="episodes per curve point (per policy)")
    p.add_argument("--final-episodes", type=int, default=40, help="final episodes (per policy)")
    p.add_argument("--eval-seed", type=int, default=123, help="evaluation seed is this + the run seed")
    p.add_argument("--num-envs", type=int, default=2, help="training envs")
    p.add_argument("--eval-num-envs", type=int, default=1, help="evaluation envs")
    p.add_argument("--parallel", action="store_true", help="ParallelEnv workers (default SerialEnv)")
    p.add_argument("--target", type=float, default=0.9, help="success level for the time-to-target columns")
    p.add_argument("--sft", nargs="*", default=[], help="overrides of the shared sft section (KEY=VALUE)")
    p.add_argument("--oes", nargs="*", default=[], help="extra Hydra overrides for Online-ES")
    p.add_argument("--ppo", nargs="*", default=[], help="extra Hydra overrides for PPO")
    p.add_argument("--grpo", nargs="*", default=[], help="extra Hydra overrides for GRPO")
    p.add_argument("--progress", action="store_true", help="tqdm bars")
    p.add_argument("--out", type=Path, default=None, help="output folder (default outputs/compare/<time>)")
    p.add_argument("--from-summaries", nargs="+", default=None, metavar="METHOD=SUMMARY",
                   help="run nothing: table and plot from recipe summaries already made (METHOD in "
                        "oes / ppo / grpo; repeat a method for its seeds), e.g. runs at a larger "
                        "budget started with the recipes themselves; they must share one SFT start")
    return p


def from_summaries(specs: list[str], target: float, out: Path) -> dict:
    """``--from-summaries``: the comparison's table and plot from summaries of runs already made."""
    runs: dict = {}
    starts: dict[str, str] = {}
    for spec in specs:
        method, sep, path = spec.partition("=")
        if not sep or method not in METHODS:
            raise SystemExit(f"--from-summaries: expected METHOD=PATH with METHOD in {sorted(METHODS)}, got {spec!r}")
        from torchrl_oes.evaluation import load_result_json

        summary = load_result_json(path)  # PATH or PATH.gz
        if "baseline" not in summary.get("final", {}):
            raise SystemExit(f"--from-summaries: {path} has no final baseline evaluation (eval.baseline=false?)")
        scenes = summary["scenes"]["mode"]
        starts[path] = sft_fingerprint(summary["sft_checkpoint"])
        by_seed = runs.setdefault(scenes, {"sft": {}}).setdefault(method, {})
        by_seed[len(by_seed)] = summary
        runs[scenes]["sft"].setdefault(len(by_seed) - 1, summary)
    if len(set(starts.values())) != 1:
        raise SystemExit(f"--from-summaries: the runs start from different SFT weights: {starts}")
    sft_path = next(iter(runs.values()))["sft"][0]["sft_checkpoint"]
    chunk_size = int(torch.load(sft_path, map_location="cpu", weights_only=True)["config"]["chunk_size"])
    budget = max(int(s.get("chunks", 0)) for ms in runs.values() for m, by in ms.items() if m != "sft"
                 for s in by.values())
    agg = aggregate(runs, target, chunk_size)
    table = format_table(agg, target, budget, chunk_size)
    fig = plot(runs, out / "compare.png", chunk_size)
    (out / "table.txt").write_text(table + "\n")
    print(table)
    print(f"plot: {fig}")
    return {"aggregate": agg, "table": table, "plot": str(fig), "sft_fingerprint": next(iter(starts.values()))}


def main(argv: list[str] | None = None) -> dict:
    p = parser()
    args = p.parse_args(argv)
    # the table reads every run's final evaluation: checked before any run starts
    for flag, value in (("--final-episodes", args.final_episodes), ("--eval-episodes", args.eval_episodes),
                        ("--budget-chunks", args.budget_chunks), ("--evals", args.evals)):
        if value < 1:
            p.error(f"{flag} must be >= 1, got {value}")
    torch.set_num_threads(1)
    out = args.out or ROOT / "outputs" / "compare" / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    if args.from_summaries:
        return from_summaries(args.from_summaries, float(args.target), out)
    t0 = time.perf_counter()
    # the shared start: train (or find in the cache) the SFT checkpoint once, before any run
    from torchrl_oes.sft import load_or_train_sft

    first = run_config(args.methods[0], args, seed=args.seeds[0], scenes=args.scenes[0],
                       run_dir=out / "sft")
    _, sft_path, _ = load_or_train_sft(first.sft, run_dir=out / "sft", overwrite=True)
    start = sft_fingerprint(sft_path)
    print(f"SFT checkpoint: {sft_path} (weights {start})", flush=True)
    runs: dict = {}
    chunk_size = None
    for scenes in args.scenes:
        for seed in args.seeds:
            for method in args.methods:
                run_dir = out / scenes / f"seed{seed}" / method
                cfg = run_config(method, args, seed=seed, scenes=scenes, run_dir=run_dir)
                chunk_size = int(cfg.sft.policy.chunk_size)
                t = time.perf_counter()
                summary = run_one(method, cfg, run_dir)
                print(f"[{time.perf_counter() - t0:7.0f}s] {scenes} seed {seed} {METHODS[method]}: "
                      f"{summary['final'].get('adapted', {}).get('success_once', float('nan')):.3f} "
                      f"(SFT {summary['final'].get('baseline', {}).get('success_once', float('nan')):.3f}), "
                      f"{summary['chunks']} chunks, {time.perf_counter() - t:.0f}s", flush=True)
                if sft_fingerprint(summary["sft_checkpoint"]) != start:
                    raise RuntimeError(f"{method} started from another SFT checkpoint: "
                                       f"{summary['sft_checkpoint']} (expected {sft_path}).")
                runs.setdefault(scenes, {}).setdefault(method, {})[seed] = summary
            # SFT-only: the baseline as the first of PPO / GRPO / Online-ES that ran evaluated it
            # at this seed (every recipe builds fresh evaluation envs, so all three give the same)
            source = next(m for m in ("ppo", "grpo", "oes") if m in args.methods)
            runs[scenes].setdefault("sft", {})[seed] = runs[scenes][source][seed]
    runs = {s: {"sft": m.pop("sft"), **m} for s, m in runs.items()}
    agg = aggregate(runs, float(args.target), chunk_size)
    table = format_table(agg, float(args.target), int(args.budget_chunks), chunk_size)
    fig = plot(runs, out / "compare.png", chunk_size)
    (out / "table.txt").write_text(table + "\n")
    result = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
              "aggregate": agg, "table": table, "plot": str(fig), "sft_checkpoint": str(sft_path),
              "sft_fingerprint": start,
              "wall_s": time.perf_counter() - t0,
              "runs": {s: {m: {str(k): v for k, v in by.items()} for m, by in ms.items()}
                       for s, ms in runs.items()}}
    (out / "results.json").write_text(json.dumps(result, indent=1, default=str))
    print(table)
    print(f"plot: {fig}\nresults: {out / 'results.json'}\ntotal {result['wall_s']:.0f}s")
    return result


if __name__ == "__main__":
    main()
