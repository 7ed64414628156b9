"""Paired comparison of evaluations that ran the same episodes (``python -m torchrl_oes.evaluation
--json``, same env config, seed and episode count): rates with 95% Wilson intervals, then for each
pair the episodes only one policy solved, the exact McNemar p-value and the per-scene up/down
counts (``torchrl_oes.evaluation.paired_comparison``).

    python benchmarks/paired_compare.py sft=SFT.json oes=OES.json control=CONTROL.json [--plot P.png] \
        [--per-scene-plot S.png]

``--plot`` draws each policy's rate with its interval; ``--per-scene-plot`` each scene's rate per
policy, side by side (``torchrl_oes.evaluation.plot_per_scene``), for pools of scenes.
"""
from __future__ import annotations

import argparse
import itertools
import json

from torchrl_oes.evaluation import EvalResult, load_result_json, paired_comparison


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="NAME=PATH of an evaluation JSON with episodes")
    parser.add_argument("--key", default="success_once", choices=["success_once", "success_at_end"])
    parser.add_argument("--plot", default=None, help="write the rates with their intervals as a PNG")
    parser.add_argument("--per-scene-plot", default=None,
                        help="write each scene's rate per policy (bars side by side) as a PNG")
    parser.add_argument("--title", default="paired evaluation")
    args = parser.parse_args(argv)
    runs = {}
    for item in args.runs:
        name, sep, path = item.partition("=")
        if not sep:
            parser.error(f"expected NAME=PATH, got {item!r}")
        if name in runs:
            parser.error(f"the name {name!r} is given twice: each run needs its own")
        try:
            runs[name] = load_result_json(path)  # PATH or PATH.gz
        except FileNotFoundError:
            parser.error(f"{name}: no evaluation JSON at {path}")
        except json.JSONDecodeError as err:
            parser.error(f"{name}: {path} is not an evaluation JSON ({err})")
    rows, recounted = [], {}
    for name, res in runs.items():
        try:
            if not isinstance(res, dict) or not res.get("episodes"):
                raise ValueError("no per-episode records")
            result = EvalResult.from_dict(res)  # recounted from the episodes
        except (KeyError, TypeError, ValueError) as err:
            parser.error(f"{name}: not an evaluation JSON with episodes (python -m torchrl_oes.evaluation "
                         f"--json): {err!r}")
        recounted[name] = result.to_dict(episodes=False)  # rates and per-scene counts
        rate, (lo, hi), n = getattr(result, args.key), getattr(result, f"{args.key}_ci"), result.num_episodes
        rows.append((name, rate, lo, hi, n))
    comparisons = {}  # every pair checked before anything is printed
    for a, b in itertools.combinations(runs, 2):
        try:  # the per-scene counts from the episodes too, as the rates
            comparisons[a, b] = paired_comparison({**runs[a], **recounted[a]}, {**runs[b], **recounted[b]},
                                                  key=args.key)
        except ValueError as err:
            parser.error(f"{a} vs {b}: {err}")
    print(f"{'policy':12s}{'n':>6s}{'rate':>8s}{'95% CI':>18s}")
    for name, rate, lo, hi, n in rows:
        print(f"{name:12s}{n:6d}{rate:8.3f}{f'[{lo:.3f}, {hi:.3f}]':>18s}")
    from torchrl_oes.provenance import provenance_differences

    # the same seeds pair the episodes' scenes and latents; on another software stack or CPU the
    # simulation itself may differ, so there the pairing holds for the inputs, not bit for bit
    unknown = [name for name, res in runs.items() if not res.get("provenance")]
    if unknown and len(runs) > 1:
        print(f"note: no provenance recorded for {', '.join(unknown)} (written before 2026-12-17): "
              "whether the evaluations ran on one software stack is not known")
    for a, b in itertools.combinations([n for n in runs if n not in unknown], 2):
        diff = provenance_differences(runs[a]["provenance"], runs[b]["provenance"])
        if diff:
            print(f"note: {a} and {b} were evaluated on different stacks ({'; '.join(diff)})")
    print(f"\n{'a vs b':24s}{'only a':>8s}{'only b':>8s}{'McNemar p':>12s}{'scenes a>b / a<b / =':>24s}")
    for (a, b), c in comparisons.items():
        scenes = f"{c['scenes_up']} / {c['scenes_down']} / {c['scenes_equal']}"
        # the exact p-value underflows float64 for the widest splits: say so instead of printing 0
        p = f"{c['p_value']:.2g}" if c["p_value"] >= 1e-300 else "<1e-300"
        print(f"{a + ' vs ' + b:24s}{c['only_a']:8d}{c['only_b']:8d}{p:>12s}{scenes:>24s}")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(1.6 + 1.2 * len(rows), 3.6))
        x = range(len(rows))
        rates = [r[1] for r in rows]
        err = [[r[1] - r[2] for r in rows], [r[3] - r[1] for r in rows]]
        ax.bar(x, rates, yerr=err, capsize=6, color="#4c72b0", alpha=0.85)
        ax.set_xticks(list(x), [f"{r[0]}\n(n = {r[4]})" for r in rows])
        ax.set_ylabel(f"{args.key} (95% Wilson CI)")
        lo = min(r[2] for r in rows)
        ax.set_ylim(max(0.0, lo - 0.1), min(1.0, max(r[3] for r in rows) + 0.05))
        ax.set_title(args.title, fontsize=10)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)
        print(f"wrote {args.plot}")
    if args.per_scene_plot:
        from torchrl_oes.evaluation import plot_per_scene

        plot_per_scene(recounted, args.per_scene_plot, args.title, key=args.key)
        print(f"wrote {args.per_scene_plot}")


if __name__ == "__main__":
    main()
