"""What each staleness rule of ``SuccessRatioSampler`` costs in episodes, on the main recipe.

Runs the recipe (``recipes/config/oes_maniskill.yaml``) in its small-|Omega| setting
(``torchrl_oes.online_es.SMALL_OMEGA_OVERRIDES``: |Omega| = 10, sigma = 0.05, Adam 1e-6, so the
policy barely moves and the rules see the same kind of episodes) with many rollout envs, once per
rule, from one SFT checkpoint and one training seed:

- ``default``: ``oes.max_staleness=1`` -- trajectories up to one update old, finished left-overs included
- ``strict``: ``oes.max_staleness=0`` -- only trajectories run wholly by the current policy
- ``in_flight``: ``oes.in_flight_only=true`` -- of the older ones, only those still running at the update

and reports, per rule: training episodes per update, the Omega trajectories that started under an
older policy (in flight across the update) and that had finished under one (left-overs), and the
trajectories dropped as stale. With ``num_envs`` large against |Omega| (the GPU sim) the strict
rule throws away every running episode at every update; ``in_flight`` keeps them but not the
left-overs. No evaluation runs: this measures sample use, not learning.

    python benchmarks/staleness_rules.py                        # 8 envs, 20 updates per rule
    python benchmarks/staleness_rules.py --num-envs 16 --updates 40 --out DIR

Outputs, under ``--out``: ``table.txt``, ``staleness.png`` (episodes per update and the Omega
make-up per rule) and ``results.json``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = ROOT / "recipes" / "config"
RULES = {"default": ["oes.max_staleness=1"], "strict": ["oes.max_staleness=0"],
         "in_flight": ["oes.max_staleness=1", "oes.in_flight_only=true"]}


def run_rule(name: str, args, extra: list[str]) -> dict:
    from hydra import compose, initialize_config_dir

    from torchrl_oes.online_es import SMALL_OMEGA_OVERRIDES, run_online_es

    overrides = [*SMALL_OMEGA_OVERRIDES, f"oes.num_updates={args.updates}", f"env.num_envs={args.num_envs}",
                 "env.parallel=false", "eval.every=0", "eval.final_episodes=0", "eval.baseline=false",
                 "logger.backend=none", f"logger.progress={str(args.progress).lower()}", f"oes.seed={args.seed}",
                 *RULES[name], *extra, f"run_dir={args.out / name}"]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(config_name="oes_maniskill", overrides=overrides)
    summary = run_online_es(cfg, run_dir=args.out / name, overwrite=True)  # a rerun replaces the rule's run
    # per Omega, from the sampler's record of it (SuccessRatioSampler.last_omega, one row per update):
    # trajectories that started / ended under an older policy, its oldest chunk's version
    omegas = [{"version": r["omega_version"], "trajectories": int(r["num_trajectories"]),
               "started_older": r["omega_in_flight"] + r["omega_left_over"], "ended_older": r["omega_left_over"],
               "oldest": r["omega_oldest_version"]} for r in summary["train_stats"]]
    episodes = summary["train_stats"][-1]["episodes"]
    later = omegas[1:]  # update 1's Omega has no older policy to mix in

    def per_omega(count) -> float:
        return sum(count(o) for o in later) / max(len(later), 1)

    return {
        "rule": name, "overrides": RULES[name], "updates": summary["updates"], "episodes": episodes,
        "omega_size": int(cfg.oes.omega_size), "max_staleness": cfg.oes.max_staleness,
        "in_flight_only": bool(cfg.oes.in_flight_only),
        "fresh_per_omega": per_omega(lambda o: o["trajectories"] - o["started_older"]),
        "episodes_per_update": episodes / max(len(omegas), 1),
        "started_older_per_omega": per_omega(lambda o: o["started_older"]),
        "ended_older_per_omega": per_omega(lambda o: o["ended_older"]),
        "dropped_stale": summary["train_stats"][-1]["dropped_stale"],  # as of the last Omega's scan
        "drift_mean": sum(r["drift"] for r in summary["train_stats"][1:]) / max(len(summary["train_stats"]) - 1, 1),
        "omegas": omegas,
    }


def table(results: list[dict], args) -> str:
    lines = [f"staleness rules: |Omega| = {results[0]['omega_size']}, {args.num_envs} envs, {args.updates} updates, training seed {args.seed}",
             f"{'rule':<10} {'episodes':>8} {'per update':>10} {'Omega: in flight':>16} {'left-overs':>10} "
             f"{'dropped':>8} {'drift':>9}"]
    for r in results:
        lines.append(f"{r['rule']:<10} {r['episodes']:>8} {r['episodes_per_update']:>10.2f} "
                     f"{r['started_older_per_omega'] - r['ended_older_per_omega']:>16.2f} "
                     f"{r['ended_older_per_omega']:>10.2f} {r['dropped_stale']:>8} {r['drift_mean']:>9.2e}")
    lines.append("Omega columns: trajectories per Omega (updates 2 on) that started under an older policy and "
                 "finished under the current one (in flight) or finished under an older one (left-overs); "
                 "dropped: trajectories the sampler dropped as stale; drift: the loss's mean drift, updates 2 on.")
    return "\n".join(lines)


def plot(results: list[dict], path: Path, args) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["rule"] for r in results]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    ax1.bar(names, [r["episodes_per_update"] for r in results], color="#4c72b0")
    ax1.set_ylabel("training episodes per update")
    ax1.set_title(f"|Ω| = {results[0]['omega_size']}, {args.num_envs} envs, {args.updates} updates")
    fresh = [r["fresh_per_omega"] for r in results]
    flight = [r["started_older_per_omega"] - r["ended_older_per_omega"] for r in results]
    left = [r["ended_older_per_omega"] for r in results]
    ax2.bar(names, fresh, label="current policy only", color="#55a868")
    ax2.bar(names, flight, bottom=fresh, label="in flight across the update", color="#dd8452")
    ax2.bar(names, left, bottom=[a + b for a, b in zip(fresh, flight)], label="left-over of an older policy",
            color="#c44e52")
    ax2.set_ylabel("trajectories per Ω (updates 2 on)")
    ax2.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rules", nargs="+", default=list(RULES), choices=list(RULES))
    parser.add_argument("--oes", nargs="*", default=[], help="more recipe overrides for every rule")
    parser.add_argument("--progress", action="store_true", help="show the recipe's progress bars")
    parser.add_argument("--out", type=Path, default=Path("outputs/staleness_rules"))
    args = parser.parse_args(argv)
    if args.num_envs < 1 or args.updates < 2:
        parser.error("--num-envs must be >= 1 and --updates >= 2 (update 1 has no older policy)")
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for name in args.rules:
        print(f"[staleness] {name}: {' '.join(RULES[name])}", flush=True)
        results.append(run_rule(name, args, list(args.oes)))
    text = table(results, args)
    print(text)
    (args.out / "table.txt").write_text(text + "\n")
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    plot(results, args.out / "staleness.png", args)
    print(f"wrote {args.out / 'table.txt'}, {args.out / 'staleness.png'}, {args.out / 'results.json'}")
    return {"results": results, "table": text, "plot": args.out / "staleness.png"}


if __name__ == "__main__":
    main()
