"""The paper's Online-ES ablations at small scale, in one run, as a table and plots.

Every variant is the main recipe (``recipes/config/oes_maniskill.yaml``) in its small-|Omega|
setting (``torchrl_oes.online_es.SMALL_OMEGA_OVERRIDES``: |Omega| = 10, sigma = 0.05, Adam 1e-6,
``target=executed``; ``--oes`` overrides it) with one change, run
from the same SFT checkpoint (one ``sft`` config, one cache entry), on the same scene(s), with
the same training seed and the same number of updates, and evaluated on the same episodes (one
evaluation seed, fresh evaluation envs). The SFT baseline (the no-update control) is evaluated
once, in the first variant's run, since its episodes are the same for every variant.

Variants (``--variants`` picks a subset; ``default`` is the reference of every group):

- ``default``: failure-aware J = +1/-1, |Omega| = 10 (8:2), constant sigma (every group)
- ``success_only``: ``oes.feedback=success_only`` (J = 1/0)  [feedback]
- ``omega5``: ``oes.omega_size=5`` (4:1)  [|Omega|]
- ``omega1``: ``oes.omega_size=1``, one success per update  [|Omega|]
- ``sigma_anneal``: sigma annealed linearly from ``--sigma-start`` (0.15) to ``--sigma-end``
  (0.05, the default's constant) over the run, the shape of the paper's 0.3 -> 0.03  [sigma]
- ``random_outcome``: a control, not in the paper: ``oes.control=random_outcome`` replaces each
  episode's outcome by a coin flip at the running success rate, so the updates are the same
  size and Omega the same S:F make-up, but J carries no signal  [control]
- ``success_only_control``: the same control for ``success_only`` (J = 1/0 from the coin flips)  [control]

Same number of updates for every variant, so |Omega| = 1 and 5 see fewer training episodes;
the table lists each run's episodes.

Outputs, under ``--out``: ``table.txt`` (final ``success_once`` with 95% Wilson intervals,
training episodes, online (perturbed) success), ``ablations.png`` (top: final success per group
against the baseline's band; bottom: online success of the perturbed rollouts against training
episodes, over a sliding window) and ``results.json`` (every run's summary).

    python benchmarks/oes_ablations.py                                   # 7 variants x 60 updates
    python benchmarks/oes_ablations.py --updates 300 --final-episodes 400  # bigger
    python benchmarks/oes_ablations.py --variants default omega1 --oes env.scenes.mode=pool
    python benchmarks/oes_ablations.py --out DIR --resume     # reuse DIR's finished variants

About 6-7 min per variant on 2 CPU cores at the default (60 updates, 200 final episodes).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = ROOT / "recipes" / "config"

GROUPS = {"feedback": ["default", "success_only"], "|Omega|": ["omega1", "omega5", "default"],
          "sigma": ["default", "sigma_anneal"],
          "control": ["default", "random_outcome", "success_only", "success_only_control"]}
LABELS = {"default": "failure-aware, |Ω|=10, fixed σ", "success_only": "success-only (J=1/0)",
          "omega5": "|Ω|=5", "omega1": "|Ω|=1", "sigma_anneal": "annealed σ",
          "random_outcome": "outcome-blind J (control)",
          "success_only_control": "success-only, outcome-blind (control)"}


def variant_overrides(name: str, args) -> list[str]:
    """The Hydra overrides that make variant ``name`` out of the recipe's default."""
    table = {
        "default": [],
        "success_only": ["oes.feedback=success_only"],
        "omega5": ["oes.omega_size=5"],
        # |S| > 2|F| with one trajectory: Omega is one success
        "omega1": ["oes.omega_size=1", "oes.success_fraction=1.0"],
        # the paper's schedule shape (0.3 -> 0.03: broad early, ending at the fixed sigma), scaled
        # to this control mode: success barely moves up to sigma = 0.1 but halves at 0.3
        "sigma_anneal": [f"oes.sigma={args.sigma_start}", f"oes.sigma_end={args.sigma_end}",
                         f"oes.anneal_updates={args.updates}"],
        # not an ablation of the paper's: J from coin flips at the running success rate
        "random_outcome": ["oes.control=random_outcome"],
        # the control of success_only: J = 1/0 from the same coin flips (sum J = 8 per Omega)
        "success_only_control": ["oes.feedback=success_only", "oes.control=random_outcome"],
    }
    if name not in table:
        raise ValueError(f"unknown variant {name!r}; choose from {sorted(table)}.")
    return table[name]


def compose_variant(name: str, args, *, run_dir: Path, with_baseline: bool):
    from hydra import compose, initialize_config_dir

    from torchrl_oes.online_es import SMALL_OMEGA_OVERRIDES

    overrides = [
        *SMALL_OMEGA_OVERRIDES,  # the ablations' reference setting (not the recipe's large-Omega default)
        f"oes.num_updates={args.updates}", f"oes.seed={args.seed}", "eval.every=0",
        f"eval.final_episodes={args.final_episodes}", f"eval.baseline={str(with_baseline).lower()}",
        f"env.num_envs={args.num_envs}", f"eval.num_envs={args.eval_num_envs}",
        f"logger.progress={str(args.progress).lower()}", "logger.backend=csv", f"run_dir={run_dir}",
        *[f"sft.{o}" for o in args.sft], *args.oes, *variant_overrides(name, args),
    ]
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name="oes_maniskill", overrides=overrides)


def _comparable(cfg) -> dict:
    """The parts of a variant's config that decide its result (logging and run dir left out)."""
    from omegaconf import OmegaConf

    config = OmegaConf.to_container(cfg, resolve=True)
    # where a run writes and how it logs do not change what it measures
    for section in (config, config.get("sft", {})):
        section.pop("logger", None)
        section.pop("run_dir", None)
    return json.loads(json.dumps(config, default=str))


def online_rate(summary: dict, window: int) -> tuple[list[int], list[float]]:
    """Success of the perturbed training episodes over the last >= ``window`` episodes."""
    rows = [{"episodes": 0, "online_successes": 0}] + summary.get("train_stats", [])
    xs, ys = [], []
    for i, row in enumerate(rows[1:], start=1):
        j = i - 1
        while j > 0 and row["episodes"] - rows[j]["episodes"] < window:
            j -= 1
        eps = row["episodes"] - rows[j]["episodes"]
        if eps >= min(window, row["episodes"]) and eps > 0:
            xs.append(row["episodes"])
            ys.append((row["online_successes"] - rows[j]["online_successes"]) / eps)
    return xs, ys


def format_table(results: dict, baseline: dict | None) -> str:
    lines = [f"{'variant':34s}{'updates':>8s}{'train eps':>10s}{'online succ':>12s}"
             f"{'n':>6s}{'success_once':>13s}{'95% CI':>18s}"]
    rows = ([("SFT baseline (no updates)", None, baseline)] if baseline else []) + [
        (LABELS.get(k, k), s, s["final"]["adapted"]) for k, s in results.items()]
    for label, s, res in rows:
        lo, hi = res["success_once_ci"]
        if s is None:
            upd = eps = online = "-"
        else:
            upd, eps = str(s["updates"]), str(s["episodes"])
            online = f"{s['online_successes'] / max(1, s['episodes']):.3f}"
        lines.append(f"{label:34s}{upd:>8s}{eps:>10s}{online:>12s}{res['num_episodes']:6d}"
                     f"{res['success_once']:13.3f}{f'[{lo:.3f}, {hi:.3f}]':>18s}")
    return "\n".join(lines)


def plot(results: dict, baseline: dict | None, path: Path, window: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = {g: [v for v in vs if v in results] for g, vs in GROUPS.items()}
    groups = {g: vs for g, vs in groups.items() if len(vs) > 1 or (vs and len(results) == 1)}
    fig, axes = plt.subplots(2, max(1, len(groups)), figsize=(4.6 * max(1, len(groups)), 7.5),
                             squeeze=False)
    colors = dict(zip(LABELS, ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")))
    for c, (group, names) in enumerate(groups.items()):
        ax = axes[0][c]
        if baseline:
            lo, hi = baseline["success_once_ci"]
            ax.axhspan(lo, hi, color="tab:gray", alpha=0.2)
            ax.axhline(baseline["success_once"], color="tab:gray", ls="--", label="SFT baseline")
        for i, name in enumerate(names):
            res = results[name]["final"]["adapted"]
            lo, hi = res["success_once_ci"]
            ax.errorbar([i], [res["success_once"]], yerr=[[res["success_once"] - lo], [hi - res["success_once"]]],
                        fmt="o", capsize=5, color=colors.get(name, "k"))
        ax.set_xticks(range(len(names)), [LABELS.get(n, n) for n in names], rotation=15, fontsize=8)
        ax.set_xlim(-0.6, len(names) - 0.4)
        ax.set_ylim(0, 1)
        ax.set_ylabel("final success_once (95% Wilson CI)")
        ax.set_title(f"ablation: {group}")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
        ax = axes[1][c]
        for name in names:
            xs, ys = online_rate(results[name], window)
            ax.plot(xs, ys, color=colors.get(name, "k"), label=LABELS.get(name, name))
        ax.set_xlabel("training episodes")
        ax.set_ylabel(f"online (perturbed) success, last {window} eps")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--variants", nargs="+", default=list(LABELS), choices=list(LABELS))
    p.add_argument("--updates", type=int, default=60, help="optimizer updates per variant")
    p.add_argument("--final-episodes", type=int, default=200, help="final evaluation episodes per policy")
    p.add_argument("--seed", type=int, default=0, help="training seed (oes.seed), the same for every variant")
    p.add_argument("--sigma-start", type=float, default=0.15, help="sigma_anneal's first sigma")
    p.add_argument("--sigma-end", type=float, default=0.05,
                   help="sigma_anneal's last sigma (default 0.05, the ablations' constant oes.sigma: "
                        "set it too when --oes changes oes.sigma)")
    p.add_argument("--num-envs", type=int, default=2, help="rollout envs")
    p.add_argument("--eval-num-envs", type=int, default=2, help="evaluation envs")
    p.add_argument("--window", type=int, default=100, help="episodes of the online-success window")
    p.add_argument("--sft", nargs="*", default=[], help="overrides of the shared sft section (KEY=VALUE)")
    p.add_argument("--oes", nargs="*", default=[], help="Hydra overrides applied to every variant")
    p.add_argument("--progress", action="store_true", help="tqdm bars")
    p.add_argument("--resume", action="store_true",
                   help="reuse a variant's finished run in --out when its config is the same")
    p.add_argument("--out", type=Path, default=None, help="output folder (default outputs/oes_ablations/<time>)")
    return p


def main(argv: list[str] | None = None) -> dict:
    from omegaconf import OmegaConf

    from torchrl_oes.online_es import run_online_es, validate_oes_config
    from torchrl_oes.sft import validate_config

    args = parser().parse_args(argv)
    torch.set_num_threads(1)
    out = args.out or ROOT / "outputs" / "oes_ablations" / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    # every config is checked before the first run starts
    cfgs = {name: compose_variant(name, args, run_dir=out / name, with_baseline=(i == 0))
            for i, name in enumerate(args.variants)}
    for cfg in cfgs.values():
        validate_oes_config(cfg)
        validate_config(cfg.sft)
    if not args.resume:
        # before any run: a variant folder that holds a run would be refused half-way through
        held = [name for name in cfgs if any((out / name / f).is_file() for f in ("summary.json", "oes_state.pt"))]
        if held:
            raise SystemExit(f"--out {out} already holds runs of {held}: pass --resume to reuse the finished "
                             "ones (a variant whose config changed is run again), or choose another --out.")
    t0 = time.perf_counter()
    results, baseline = {}, None
    for name, cfg in cfgs.items():
        record, config = out / name / "variant.json", _comparable(cfg)
        saved = json.loads(record.read_text()) if args.resume and record.is_file() else None
        if saved is not None and saved["config"] == config:
            summary = saved["summary"]
            print(f"{name}: reusing the finished run in {record.parent}", flush=True)
        else:
            if saved is not None:
                print(f"{name}: the run in {record.parent} used another config; running it again", flush=True)
            # with --resume a variant whose config changed, or whose run was cut off before its
            # record, is run again in its folder (without --resume a held folder was refused above)
            summary = run_online_es(cfg, run_dir=out / name, overwrite=bool(args.resume))
            summary["oes_config"] = OmegaConf.to_container(cfg.oes, resolve=True)
            record.write_text(json.dumps({"config": config, "summary": summary}, indent=1, default=str))
        baseline = baseline or summary["final"].get("baseline")
        results[name] = summary
        res = summary["final"].get("adapted", {})
        print(f"[{time.perf_counter() - t0:6.0f}s] {name}: {res.get('success_once', float('nan')):.3f} "
              f"after {summary['updates']} updates, {summary['episodes']} training episodes", flush=True)
    table = format_table(results, baseline)
    fig = plot(results, baseline, out / "ablations.png", int(args.window))
    (out / "table.txt").write_text(table + "\n")
    result = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
              "baseline": baseline, "table": table, "plot": str(fig), "wall_s": time.perf_counter() - t0,
              "runs": results}
    (out / "results.json").write_text(json.dumps(result, indent=1, default=str))
    print(table)
    print(f"plot: {fig}\nresults: {out / 'results.json'}\ntotal {result['wall_s']:.0f}s")
    return result


if __name__ == "__main__":
    main()
