"""Training-seed spread of Online-ES runs: success after each evaluated update, per seed, and how
many seeds reach a target.

Reads the recipe's ``summary.json`` of each run (its curve: the adapted policy's evaluations at
the updates ``eval.every`` chose; a resumed run's summary carries the earlier points too) and,
optionally, a fresh evaluation of each run's final checkpoint (``python -m
torchrl_oes.evaluation ... --json``). Prints a markdown table (success_once with its 95% Wilson
interval at every update where all runs that got that far were evaluated on at least
``--min-episodes`` episodes, the fresh evaluation last), then per update how many runs were at or
above ``--target``; ``--plot`` draws success vs updates, one line per run, the fresh evaluations as
open squares.

``--online`` reads the training's own outcomes instead of the curve: the online (perturbed)
success of the Omega each accepted policy filled (``train_stats`` row u + 1 is the Omega of the
policy after u updates; the last policy's is ``final_check``, with ``oes.step_check.final=true``),
and names each run's ``oes.keep_best`` policy — how well the free online rate ranks checkpoints
against their fresh evaluation — and each ``oes.lr_schedule=plateau`` restart (dotted in the plot).

    python benchmarks/seed_summary.py s0=RUN0/summary.json s1=RUN1/summary.json \\
        --fresh s0=FRESH0.json s1@8=FRESH1_AT8.json --target 0.95 --plot seeds.png
    python benchmarks/seed_summary.py --online s0=RUN0/summary.json --fresh s0@best=FRESH0_BEST.json \\
        s0=FRESH0.json --plot online.png
"""
from __future__ import annotations

import argparse

from torchrl_oes.evaluation import load_result_json, wilson_interval


def _pairs(items: list[str], what: str, parser) -> dict[str, str]:
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            parser.error(f"{what}: expected NAME=PATH, got {item!r}")
        if name in out:
            parser.error(f"{what}: {name!r} given twice")
        out[name] = path
    return out


def curve_points(summary: dict) -> dict[int, tuple[int, int]]:
    """update -> (successes, episodes) of the adapted policy at each point after update 0."""
    points = {}
    for point in summary.get("curve", []):
        res = point.get("adapted")
        if res is None or int(point["update"]) == 0:
            continue  # update 0 is the SFT policy (the baseline row)
        points[int(point["update"])] = (int(res["num_success_once"]), int(res["num_episodes"]))
    if not points and "curve" not in summary:
        raise ValueError("not an Online-ES recipe summary (no 'curve'): pass RUN/summary.json")
    return points


def online_points(summary: dict) -> dict[int, tuple[int, int]]:
    """update -> (successes, episodes) online: the perturbed episodes of the Omega that the
    accepted policy after that many updates filled (update 0: the SFT policy)."""
    if "train_stats" not in summary:
        raise ValueError("not an Online-ES recipe summary (no 'train_stats'): pass RUN/summary.json")
    points = {}
    for row in summary["train_stats"]:
        if "judged_episodes" in row:
            points[int(row["update"]) - 1] = (int(row["judged_successes"]), int(row["judged_episodes"]))
    last = summary.get("final_check")
    if last:
        points[int(last["after_update"])] = (int(last["judged_successes"]), int(last["judged_episodes"]))
    return points


def _cell(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"{k / n:.3f} [{lo:.3f}, {hi:.3f}]"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="NAME=PATH of a recipe summary.json")
    parser.add_argument("--fresh", nargs="*", default=[],
                        help="NAME=PATH (or NAME@UPDATES=PATH, NAME@best=PATH) of a fresh evaluation JSON of "
                             "that run's final checkpoint (of its checkpoint after UPDATES updates, of the "
                             "policy its oes.keep_best kept)")
    parser.add_argument("--fresh-baseline", default=None, help="the SFT baseline's fresh evaluation JSON")
    parser.add_argument("--target", type=float, default=0.95)
    parser.add_argument("--min-episodes", type=int, default=200,
                        help="curve points evaluated on fewer episodes are left out of the table (and named "
                             "in the 'k of m runs' lines)")
    parser.add_argument("--plot", default=None, help="write success vs updates as a PNG")
    parser.add_argument("--online", action="store_true",
                        help="the online (perturbed) success of each accepted policy's Omega instead of "
                             "the evaluation curve, and each run's oes.keep_best policy")
    args = parser.parse_args(argv)
    if not 0 < args.target <= 1:
        parser.error(f"--target must be in (0, 1], got {args.target}")
    runs = _pairs(args.runs, "runs", parser)
    points, baseline, last, best, restarts = {}, None, {}, {}, {}
    for name, path in runs.items():
        summary = load_result_json(path)  # PATH or PATH.gz
        if summary.get("best"):
            best[name] = int(summary["best"]["update"])
        if summary.get("lr_restarts"):  # oes.lr_schedule=plateau
            restarts[name] = summary["lr_restarts"]
        # every point first: a run's points on fewer than --min-episodes are left out of the table
        # below, and named in the "k of m runs" lines (not silently dropped from them)
        points[name] = online_points(summary) if args.online else curve_points(summary)
        last[name] = int(summary.get("updates", max(points[name], default=0)))
        base = summary.get("final", {}).get("baseline")
        if base is not None and baseline is None and not args.online:
            baseline = (int(base["num_success_once"]), int(base["num_episodes"]))
    raw = points
    points = {name: {u: kn for u, kn in p.items() if kn[1] >= args.min_episodes} for name, p in raw.items()}
    fresh: dict[str, dict[int | None, tuple[int, int]]] = {}  # run -> updates -> (k, n)
    items = _pairs(args.fresh, "--fresh", parser)
    if args.fresh_baseline:
        items = {"SFT baseline": args.fresh_baseline, **items}
    for key, path in items.items():
        name, at, upd = key.partition("@")
        if name != "SFT baseline" and name not in runs:
            parser.error(f"--fresh names a run that is not given: {name!r}")
        if at and upd == "best":
            if name not in best:
                parser.error(f"--fresh {key!r}: run {name!r} kept no best policy (no 'best' in its summary)")
            upd = str(best[name])
        if at and not upd.isdigit():
            parser.error(f"--fresh {key!r}: expected NAME@UPDATES with an integer, or NAME@best")
        res = load_result_json(path)
        u = None if name == "SFT baseline" else (int(upd) if at else last[name])
        got = (int(res["num_success_once"]), int(res["num_episodes"]))
        if fresh.get(name, {}).get(u, got) != got:  # e.g. NAME@best and NAME@12 naming one update
            parser.error(f"--fresh {key!r}: run {name!r} after {u} updates already has a different "
                         f"evaluation ({fresh[name][u][0]} / {fresh[name][u][1]}, this one {got[0]} / {got[1]})")
        fresh.setdefault(name, {})[u] = got
    updates = sorted({u for p in points.values() for u in p})
    fresh_updates = sorted({u for name, d in fresh.items() for u in d if u is not None})
    def span(ns):
        ns = sorted(set(ns))
        return str(ns[0]) if len(ns) == 1 else f"{ns[0]}–{ns[-1]}"

    def n_range(u):  # the runs' episodes in one column (the SFT row says its own)
        return span(p[u][1] for p in points.values() if u in p)

    def fresh_n(u):
        return span(d[u][1] for name, d in fresh.items() if name != "SFT baseline" and u in d)

    kind = "online after" if args.online else "after"
    head = ["run"] + [f"{kind} {u} (n = {n_range(u)})" for u in updates]
    head += [f"fresh eval after {u} (n = {fresh_n(u)})" for u in fresh_updates]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    if baseline is not None or "SFT baseline" in fresh:  # the frozen SFT policy (same eval seed at every point)
        sft = fresh.get("SFT baseline", {}).get(None)
        # one evaluation of the frozen policy, repeated in every column: its own n
        ns = ([f"n = {baseline[1]}"] if baseline else []) + ([f"fresh n = {sft[1]}"] if sft else [])
        row = [f"SFT baseline (no updates; {', '.join(ns)})"] + [_cell(*baseline) if baseline else "–" for _ in updates]
        row += [_cell(*sft) if sft else "–" for _ in fresh_updates]
        lines.append("| " + " | ".join(row) + " |")
    for name in runs:
        row = [name] + [_cell(*points[name][u]) if u in points[name] else "–" for u in updates]
        row += [_cell(*fresh[name][u]) if u in fresh.get(name, {}) else "–" for u in fresh_updates]
        lines.append("| " + " | ".join(row) + " |")
    print("\n".join(lines))
    print()
    for u in updates:
        got = [name for name in runs if u in points[name]]
        hit = [name for name in got if points[name][u][0] / points[name][u][1] >= args.target]
        few = [f"{name} (n = {raw[name][u][1]})" for name in runs if u in raw[name] and u not in points[name]]
        print(f"{kind} {u} updates: {len(hit)} of {len(got)} runs at or above {args.target} ({', '.join(hit) or 'none'})"
              + (f"; not counted, evaluated on fewer than {args.min_episodes}: {', '.join(few)}" if few else ""))
    for u in fresh_updates:
        got = [name for name in runs if u in fresh.get(name, {})]
        hit = [name for name in got if fresh[name][u][0] / fresh[name][u][1] >= args.target]
        print(f"fresh evaluation after {u} updates: {len(hit)} of {len(got)} runs at or above {args.target} "
              f"({', '.join(hit) or 'none'})")
    judged = {}
    for name, u in best.items():
        k, n = points[name].get(u, (None, None))
        here = ("online " if args.online else "") + (_cell(k, n) if k is not None else "no point")
        got = fresh.get(name, {}).get(u)
        if got:
            judged[name] = got[0] / got[1] >= args.target
        print(f"{name}: oes.keep_best kept the policy after {u} updates ({here}"
              + (f"; fresh {_cell(*got)})" if got else ")"))
    for name, rs in restarts.items():
        for r in rs:
            print(f"{name}: oes.lr_schedule=plateau restarted after {r['after_update']} updates (online "
                  f"{r['rate']:.3f}; best {r['best_rate']:.3f} after {r['best_update']}): lr {r['lr_from']:.3g} -> "
                  f"{r['lr_to']:.3g}" + (f", from the policy after {r['best_update']}" if r["restored"] else ""))
    if judged:
        hit = [name for name, ok in judged.items() if ok]
        print(f"fresh evaluation of the oes.keep_best policy: {len(hit)} of {len(judged)} runs at or above "
              f"{args.target} ({', '.join(hit) or 'none'})")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4.5))
        for name in runs:
            line = dict(points[name])
            if baseline is not None:
                line.setdefault(0, baseline)  # every run starts at the SFT policy
            us = sorted(line)
            ks = [line[u] for u in us]
            rate = [k / n for k, n in ks]
            ci = [wilson_interval(k, n) for k, n in ks]
            bars = ax.errorbar(us, rate, yerr=[[r - lo for r, (lo, _) in zip(rate, ci)],
                                               [hi - r for r, (_, hi) in zip(rate, ci)]],
                               marker="o", capsize=3, label=name)
            color = bars.lines[0].get_color()
            got = {u: kn for u, kn in fresh.get(name, {}).items() if u is not None}
            if got:
                fu = sorted(got)
                ax.plot(fu, [got[u][0] / got[u][1] for u in fu], "s", mfc="none", ms=9, color=color)
            for r in restarts.get(name, []):  # the updates after it start from the best policy
                ax.axvline(r["after_update"] + 0.5, color=color, ls=":", lw=1)
            if name in best and best[name] in line:
                k, n = line[best[name]]
                ax.plot([best[name]], [k / n], "*", ms=14, color=color)
        if baseline is not None:
            ax.axhline(baseline[0] / baseline[1], color="gray", ls=":", label="SFT baseline")
        ax.axhline(args.target, color="k", ls="--", lw=0.8, label=f"target {args.target}")
        ax.set_xlabel("Online-ES updates")
        ax.set_ylabel(("online (perturbed) success" if args.online else "success_once") + " (95% Wilson CI)")
        ax.set_title(f"training seeds\n(points with n >= {args.min_episodes}; squares: fresh evaluation"
                     + ("; stars: oes.keep_best" if best else "")
                     + ("; dotted: plateau restarts" if restarts else "") + ")", fontsize=9)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
