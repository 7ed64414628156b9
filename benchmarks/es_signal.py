"""How much ES signal one Online-ES update carries, measured from per-trajectory gradients.

An update follows ``g = 1/|Ω| Σ_i J_i h_i`` with ``h_i = ∇_θ Σ_k ‖τ̂_ik − π_θ(o_ik, z_ik)‖²`` (the
Online-ES loss of trajectory ``i`` at ``J = 1``). With the policy frozen, this collects ``n``
perturbed trajectories as the recipe does (same env, perturbation, SFT checkpoint), computes every
``h_i`` through :class:`~torchrl_oes.objectives.OnlineESLoss` and, from their Gram matrix:

- ``rho``: the signal share of one trajectory, ``‖E[J h]‖² / E[‖J h‖²]``, with ``‖E[J h]‖²``
  estimated without bias (the U-statistic ``Σ_{i≠j} J_i J_j h_i·h_j / (n(n−1))``) and a 95%
  bootstrap interval. With ``oes.mirrored=true`` the unit is the pair (``J_a h_a + J_b h_b``:
  its two episodes share ``z`` and are not independent), and ``|Ω| = 10`` is 5 pairs. An update over ``|Ω|`` trajectories then points along ``E[J h]`` with
  ``cos² ≈ |Ω|ρ / (|Ω|ρ + 1 − ρ)``: the table gives that cosine at ``|Ω| = 10`` and the ``|Ω|``
  that a cosine of 0.5 would need.
- ``cos10``: the mean cosine between the update directions of two disjoint random Ω's of 10
  trajectories, measured (``> 0``: consecutive updates agree on a direction; two independent
  updates that each make a cosine ``c`` with ``E[J h]`` make about ``c²`` with each other).
- the same with **outcome-blind** ``J`` (the ``J``'s permuted over trajectories: what
  ``oes.control=random_outcome`` sees) as the null, and with **centered** ``J`` (``J − mean J``:
  what is left of the direction once the part that does not depend on the outcome,
  ``mean(J) · E[h]``, is removed). A ``rho`` of the real ``J`` no larger than the permuted one's
  means the update direction does not come from the outcomes.

Both regression targets are measured on the same trajectories (``--targets`` picks one):
``executed`` (``clip(τ + ε)``) and ``perturbed`` (``τ + ε``, the recipe's default). Settings are
the recipe's; ``--oes`` overrides them (several ``--setting NAME OVERRIDES...`` groups measure
several settings in one run). The policy is the SFT baseline, or the recipe's ``base_checkpoint``
when one is given (e.g. a run's ``oes_actor_1.pt``: the signal the next update would follow).
Episodes are taken as they come (the recipe's 8:2 selection of Ω is not applied: ``rho`` is a
per-trajectory quantity).

    python benchmarks/es_signal.py                          # the recipe's settings (sigma 0.02), 300 trajectories
    python benchmarks/es_signal.py --setting sigma0.02_mirrored oes.sigma=0.02 oes.mirrored=true
    python benchmarks/es_signal.py --trajectories 600 --setting sigma0.05 oes.sigma=0.05 --setting sigma0.02 oes.sigma=0.02
    python benchmarks/es_signal.py --targets perturbed --oes base_checkpoint=RUN/oes_actor_1.pt   # after update 1
    python benchmarks/es_signal.py --from-results A/results.json B/results.json --out AB   # one table, one plot

Outputs under ``--out``: ``table.txt``, ``es_signal.png`` (predicted cosine against ``|Ω|`` per
setting and target, real vs outcome-blind ``J``), ``results.json`` and ``grams.pt`` (per setting
and target the ``h_i·h_j`` Gram matrix, with the outcomes and pair ids).
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = ROOT / "recipes" / "config"
TARGETS = ("executed", "perturbed")


def compose(overrides: list[str]):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return hydra_compose(config_name="oes_maniskill", overrides=overrides)


def collect_trajectories(cfg, actor, num: int, *, progress: bool = False):
    """``num`` complete perturbed trajectories of the frozen ``actor`` (the recipe's rollout env).

    Returns ``(trajectories, perturbation)``: dicts with ``td`` (the trajectory's chunks, ``[L]``),
    ``success`` and ``pair`` (the mirrored pair's id, ``None`` without mirroring), and the env's
    :class:`~torchrl_oes.transforms.TrajectoryPerturbation` (its record keys).
    """
    from torchrl.collectors import Collector
    from tqdm.auto import tqdm

    from torchrl_oes.online_es import feedback_success_key, make_oes_env

    env, perturbation = make_oes_env(cfg, actor)
    num_envs = int(cfg.env.num_envs)
    chunks_per_episode = -(-int(cfg.env.max_episode_steps) // actor.chunk_size)
    collector = Collector(env, actor, frames_per_batch=num_envs * chunks_per_episode,
                          total_frames=-1, auto_register_policy_transforms=False)
    success_key = feedback_success_key(cfg.oes)  # J as the recipe reads it (oes.success, oes.mirrored)
    trajs, partial = [], {}
    bar = tqdm(total=num, desc="trajectories", disable=not progress)
    try:
        with torch.no_grad():
            for batch in collector:
                for e in range(num_envs):
                    row, start = batch[e], 0
                    for t in torch.nonzero(row["next", "done"].reshape(-1)).flatten().tolist():
                        td = torch.cat(partial.pop(e, []) + [row[start : t + 1]])
                        start = t + 1
                        # the pair id TrajectoryPerturbation records (what SuccessRatioSampler reads)
                        pair = int(td[perturbation.pair_key][-1]) if cfg.oes.mirrored else None
                        trajs.append({"td": td, "success": bool(td[success_key][-1].item()), "pair": pair})
                        bar.update(1)
                    if start < row.shape[0]:
                        partial.setdefault(e, []).append(row[start:])
                if len(trajs) >= num:
                    break
    finally:
        bar.close()
        collector.shutdown()
    trajs = trajs[:num]
    if cfg.oes.mirrored:  # whole pairs only: the cut at num may have split the last one
        count: dict = {}
        for t in trajs:
            count[t["pair"]] = count.get(t["pair"], 0) + 1
        trajs = [t for t in trajs if count[t["pair"]] == 2]
    return trajs, perturbation


def trajectory_gradients(loss_fn, trajs: list[dict]) -> tuple[torch.Tensor, list[float]]:
    """``[n, P]`` gradients ``h_i`` of each trajectory's loss at ``J = 1``, and each one's drift.

    Kept in the parameters' dtype (float32: 4 bytes per parameter and trajectory, 2.1 GB for
    3,000 trajectories of 174k parameters); :func:`gram_matrix` takes the products in float64.
    """
    params = [p for p in loss_fn.parameters() if p.requires_grad]
    grads, drifts = None, []
    for i, traj in enumerate(trajs):
        td = traj["td"].clone()
        td.set("feedback", torch.ones(td.shape[0]))
        out = loss_fn(td)
        h = torch.cat([g.reshape(-1) for g in torch.autograd.grad(out["loss_oes"], params)])
        if grads is None:
            grads = h.new_empty(len(trajs), h.numel())
        grads[i] = h
        drifts.append(float(out["drift"]))  # NaN when the batch has no tau
    return grads, drifts


def gram_matrix(grads: torch.Tensor, block: int = 8192) -> torch.Tensor:
    """``h_i·h_j`` in float64, over column blocks (no float64 copy of the whole ``[n, P]``)."""
    gram = torch.zeros(grads.shape[0], grads.shape[0], dtype=torch.float64)
    for start in range(0, grads.shape[1], block):
        g = grads[:, start : start + block].double()
        gram += g @ g.T
    return gram


def unit_gram(gram: torch.Tensor, J: torch.Tensor, groups: torch.Tensor | None) -> torch.Tensor:
    """Gram matrix of the independent units' update vectors ``Σ_{i ∈ unit} J_i h_i``.

    Units are trajectories, or whole mirrored pairs when ``groups`` gives each trajectory's pair:
    the two episodes of a pair share ``z`` and get ``±ε``, so they are not independent samples.
    """
    weighted = gram * J[:, None] * J[None, :]
    if groups is None:
        return weighted
    ids, unit = torch.unique(groups, return_inverse=True)
    onehot = torch.zeros(ids.numel(), J.numel(), dtype=gram.dtype)
    onehot[unit, torch.arange(J.numel())] = 1.0
    return onehot @ weighted @ onehot.T


def signal_share(ug: torch.Tensor) -> tuple[float, float]:
    """``(‖E[u]‖², E[‖u‖²])`` over the units ``u`` of a unit Gram matrix (U-statistic for the first)."""
    m = ug.shape[0]
    diag = ug.diagonal()
    return float((ug.sum() - diag.sum()) / (m * (m - 1))), float(diag.mean())


def rho_of(ug: torch.Tensor) -> float:
    signal, second = signal_share(ug)
    return signal / second if second > 0 else 0.0


def bootstrap_rho(ug: torch.Tensor, reps: int, gen: torch.Generator) -> list[float]:
    """95% bootstrap interval of ``rho`` over the units; pairs of copies of one unit are left out
    of the U-statistic (they would count ``‖u‖²`` as signal)."""
    m, vals = ug.shape[0], []
    for _ in range(reps):
        idx = torch.randint(m, (m,), generator=gen)
        sub = ug[idx][:, idx]
        distinct = idx[:, None] != idx[None, :]
        signal = float(sub[distinct].sum() / distinct.sum())
        second = float(sub.diagonal().mean())
        vals.append(signal / second if second > 0 else 0.0)
    vals.sort()
    return [vals[int(0.025 * reps)], vals[int(0.975 * reps) - 1]]


def subset_cosine(gram: torch.Tensor, J: torch.Tensor, size: int, reps: int, gen: torch.Generator,
                  groups: torch.Tensor | None = None) -> float:
    """Mean cosine between ``Σ J h`` over two disjoint random subsets of ``size`` trajectories
    (whole mirrored pairs: ``groups`` gives each trajectory's pair index)."""
    if groups is None:
        groups = torch.arange(J.numel())
    ids = torch.unique(groups)
    per_group = max(1, J.numel() // ids.numel())
    take = max(1, size // per_group)
    if 2 * take > ids.numel():
        return float("nan")
    cos = []
    for _ in range(reps):
        perm = ids[torch.randperm(ids.numel(), generator=gen)]
        a = torch.isin(groups, perm[:take]).double() * J
        b = torch.isin(groups, perm[take : 2 * take]).double() * J
        ab, aa, bb = a @ gram @ b, a @ gram @ a, b @ gram @ b
        cos.append(float(ab / (aa * bb).clamp_min(1e-300).sqrt()))
    return sum(cos) / len(cos)


def predicted_cosine(rho: float, units: float) -> float:
    """Expected cosine between the mean of ``units`` independent update vectors and their mean."""
    if rho <= 0:
        return 0.0
    return math.sqrt(units * rho / (units * rho + 1 - rho))


def omega_for_cosine(rho: float, cos: float = 0.5) -> float:
    """Units at which the predicted cosine reaches ``cos`` (``inf`` without measurable signal)."""
    if rho <= 0:
        return float("inf")
    c2 = cos * cos
    return c2 * (1 - rho) / (rho * (1 - c2))


def analyse(gram: torch.Tensor, success: torch.Tensor, groups: torch.Tensor | None, *,
            omega: int, reps: int, seed: int, feedback: str = "failure_aware") -> dict:
    """Every statistic of the module docstring from the Gram matrix ``h_i·h_j`` and the outcomes.

    With ``groups`` (mirrored pairs) ``rho`` is per pair and ``|Ω|`` counts trajectories, so
    ``|Ω| = 10`` is 5 pairs.
    """
    gen = torch.Generator().manual_seed(seed)
    # the J the update weights each trajectory with: +1 / -1, or 1 / 0 with oes.feedback=success_only
    J = success.double() if feedback == "success_only" else success.double() * 2 - 1
    size = 1 if groups is None else J.numel() / torch.unique(groups).numel()
    rows = {}
    for name, Jv in (("real J", J), ("centered J", J - J.mean())):
        ug = unit_gram(gram, Jv, groups)
        rho = rho_of(ug)
        # the outcome-blind null: the same J values, shuffled over trajectories
        null = sorted(rho_of(unit_gram(gram, Jv[torch.randperm(Jv.numel(), generator=gen)], groups))
                      for _ in range(reps))
        shuffled = Jv[torch.randperm(Jv.numel(), generator=gen)]
        rows[name] = {
            "rho": rho, "rho_ci": bootstrap_rho(ug, reps, gen), "unit_size": size,
            "rho_null_mean": sum(null) / reps, "rho_null_95": null[int(0.95 * reps) - 1],
            "p_value": (1 + sum(v >= rho for v in null)) / (reps + 1),
            "cos_pred": predicted_cosine(rho, omega / size),
            "omega_for_cos_0.5": size * omega_for_cosine(rho),
            f"cos{omega}": subset_cosine(gram, Jv, omega, reps, gen, groups),
            f"cos{omega}_blind": subset_cosine(gram, shuffled, omega, reps, gen, groups),
        }
    return rows


def format_table(results: dict, omega: int) -> str:
    w = max([22] + [len(name) + 2 for name in results])  # the setting column fits the longest name
    head = (f"{'setting':{w}s}{'target':10s}{'J':12s}{'n':>5s}{'succ':>6s}{'rho':>10s}{'95% CI':>22s}"
            f"{'null 95%':>10s}{'p':>7s}{f'cos@{omega}':>9s}{f'meas@{omega}':>9s}{'blind':>8s}"
            f"{'|Ω| cos.5':>11s}")
    lines = [head]
    for setting, res in results.items():
        for target, rows in res["targets"].items():
            for jname, r in rows.items():
                lo, hi = r["rho_ci"]
                need = r["omega_for_cos_0.5"]
                lines.append(
                    f"{setting:{w}s}{target:10s}{jname:12s}{res['n']:5d}{res['success_rate']:6.2f}"
                    f"{r['rho']:10.5f}{f'[{lo:.5f}, {hi:.5f}]':>22s}{r['rho_null_95']:10.5f}"
                    f"{r['p_value']:7.3f}{r['cos_pred']:9.3f}{r[f'cos{omega}']:9.3f}"
                    f"{r[f'cos{omega}_blind']:8.3f}{('inf' if math.isinf(need) else f'{need:.0f}'):>11s}")
    return "\n".join(lines)


def plot(results: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    omegas = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2500, 5000]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, jname in zip(axes, ("real J", "centered J")):
        for setting, res in results.items():
            for target, rows in res["targets"].items():
                r = rows[jname]
                size = r.get("unit_size", 1)
                line, = ax.plot(omegas, [predicted_cosine(r["rho"], w / size) for w in omegas],
                                marker="o", ms=3, label=f"{setting}, {target}")
                ax.plot(omegas, [predicted_cosine(r["rho_null_95"], w / size) for w in omegas], ls=":",
                        color=line.get_color(), lw=1)
        ax.axvline(10, color="gray", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.set_xlabel("|Ω| (trajectories per update)")
        ax.set_title(f"{jname}: update direction vs E[J h] (dotted: outcome-blind 95%)", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("predicted cosine")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def replot(paths: list[Path], out: Path, omega: int) -> dict:
    """One table and plot of the settings of several earlier runs (their ``results.json``)."""
    results = {}
    for path in paths:
        from torchrl_oes.evaluation import load_result_json

        run = load_result_json(path)  # PATH or PATH.gz
        if int(run["args"]["omega"]) != omega:
            raise ValueError(f"{path} was tabulated at --omega {run['args']['omega']}, not {omega}: "
                             "its cosine columns would not match (pass the same --omega).")
        for name, res in run["results"].items():
            if name in results:
                raise ValueError(f"setting {name!r} appears in more than one of {[str(p) for p in paths]}: "
                                 "name the runs' settings apart (--setting NAME ...)")
            results[name] = res
    out.mkdir(parents=True, exist_ok=True)
    table, fig = write_table_and_plot(results, out, omega)
    print(table)
    print(f"plot: {fig}")
    return {"results": results, "table": table, "plot": str(fig), "sources": [str(p) for p in paths]}


def write_table_and_plot(results: dict, out: Path, omega: int) -> tuple[str, Path]:
    """``out/table.txt`` and ``out/es_signal.png`` of ``results``; returns the table and the plot's path."""
    table = format_table(results, omega)
    (out / "table.txt").write_text(table + "\n")
    return table, plot(results, out / "es_signal.png")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--trajectories", type=int, default=300, help="trajectories per setting")
    p.add_argument("--omega", type=int, default=10, help="|Ω| of the cosine columns")
    p.add_argument("--reps", type=int, default=500, help="permutations / bootstrap resamples / subset pairs")
    p.add_argument("--setting", nargs="+", action="append", metavar=("NAME", "OVERRIDE"),
                   help="a named setting and its Hydra overrides (repeatable); default: the recipe's")
    p.add_argument("--oes", nargs="*", default=[], help="Hydra overrides for every setting")
    p.add_argument("--sft", nargs="*", default=[], help="overrides of the shared sft section")
    p.add_argument("--seed", type=int, default=0, help="oes.seed of the rollouts")
    p.add_argument("--targets", nargs="+", choices=TARGETS, default=list(TARGETS),
                   help="regression targets to measure (each costs one gradient per trajectory)")
    p.add_argument("--progress", action="store_true", help="tqdm bars")
    p.add_argument("--out", type=Path, default=None, help="output folder (default outputs/es_signal/<time>)")
    p.add_argument("--from-results", nargs="+", type=Path, default=None, metavar="RESULTS_JSON",
                   help="collect nothing: one table and plot of earlier runs' results.json (setting names must differ)")
    return p


def main(argv: list[str] | None = None) -> dict:
    from torchrl_oes.online_es import load_base_checkpoint, make_oes_loss, validate_oes_config
    from torchrl_oes.sft import load_or_train_sft, validate_config

    args = parser().parse_args(argv)
    for name in ("omega", "reps"):
        if getattr(args, name) < 1:
            parser().error(f"--{name} must be >= 1, got {getattr(args, name)}")
    out = args.out or ROOT / "outputs" / "es_signal" / time.strftime("%Y%m%d-%H%M%S")
    if args.from_results:
        return replot(args.from_results, out, args.omega)
    if args.trajectories < 2 * args.omega:
        raise ValueError(f"--trajectories ({args.trajectories}) must be >= 2 * --omega ({args.omega}).")
    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    names = [s[0] for s in (args.setting or [["default"]])]
    if len(set(names)) != len(names):
        parser().error(f"--setting: each setting needs its own name, got {names}")
    settings = {s[0]: s[1:] for s in (args.setting or [["default"]])}
    base = ["env.parallel=false", f"oes.seed={args.seed}", "logger.progress=false",
            *[f"sft.{o}" for o in args.sft], *args.oes]
    cfgs = {name: compose(base + list(ov)) for name, ov in settings.items()}
    for name, cfg in cfgs.items():  # every setting is checked before the first collects
        validate_oes_config(cfg)
        validate_config(cfg.sft)
        if cfg.oes.get("control", None) is not None:
            raise ValueError(f"setting {name!r}: oes.control={cfg.oes.control!r} is not applied here (the ES "
                             "signal is measured on the real outcomes); drop it.")
        if cfg.oes.get("feedback_baseline", None) not in (None, "none"):
            raise ValueError(f"setting {name!r}: oes.feedback_baseline={cfg.oes.feedback_baseline!r} would zero every "
                             "per-trajectory gradient (each h_i is taken alone, at J = 1, where J - mean J = 0); "
                             "the ES baseline is the table's 'centered J' row: drop the override.")
    t0, results, saved = time.perf_counter(), {}, {}
    for name, cfg in cfgs.items():
        if cfg.get("base_checkpoint", None) is not None:  # the recipe's base_checkpoint: e.g. a run's oes_actor_1.pt
            actor, policy_path, _ = load_base_checkpoint(cfg.base_checkpoint, cfg)
        else:
            actor, policy_path, _ = load_or_train_sft(cfg.sft, run_dir=out / "sft", overwrite=True)
        torch.manual_seed(int(cfg.oes.seed))
        t_collect = time.perf_counter()
        trajs, perturbation = collect_trajectories(cfg, actor, args.trajectories, progress=args.progress)
        t_collect = time.perf_counter() - t_collect
        success = torch.tensor([t["success"] for t in trajs])
        groups = None
        if cfg.oes.mirrored:
            ids = {p: i for i, p in enumerate(dict.fromkeys(t["pair"] for t in trajs))}
            groups = torch.tensor([ids[t["pair"]] for t in trajs])
        res = {"overrides": list(settings[name]), "policy": str(policy_path), "n": len(trajs),
               "success_rate": float(success.float().mean()), "collect_s": t_collect, "targets": {}}
        if groups is not None:
            pair_success = {}
            for t in trajs:
                pair_success.setdefault(t["pair"], []).append(t["success"])
            full = [v for v in pair_success.values() if len(v) == 2]
            res["pairs"], res["discordant_pairs"] = len(full), sum(v[0] != v[1] for v in full)
        for target in args.targets:
            cfg.oes.target = target
            loss_fn = make_oes_loss(cfg, actor, perturbation)
            grads, drifts = trajectory_gradients(loss_fn, trajs)
            # the Gram matrix is all the analysis needs: kept to re-analyse without re-collecting
            gram = gram_matrix(grads)
            del grads
            saved.setdefault(name, {"success": success, "groups": groups})[target] = gram
            res["targets"][target] = analyse(gram, success, groups, omega=args.omega, reps=args.reps,
                                             seed=args.seed, feedback=cfg.oes.feedback)
            res.setdefault("drift_max", {})[target] = max(drifts)
        results[name] = res
        print(f"[{time.perf_counter() - t0:5.0f}s] {name}: {len(trajs)} trajectories, success "
              f"{res['success_rate']:.3f}" + (f", {res['discordant_pairs']}/{res['pairs']} discordant pairs"
                                              if groups is not None else ""), flush=True)
    table, fig = write_table_and_plot(results, out, args.omega)
    torch.save(saved, out / "grams.pt")
    result = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
              "results": results, "table": table, "plot": str(fig), "wall_s": time.perf_counter() - t0}
    (out / "results.json").write_text(json.dumps(result, indent=1, default=str))
    print(table)
    print(f"plot: {fig}\nresults: {out / 'results.json'}\ntotal {result['wall_s']:.0f}s")
    return result


if __name__ == "__main__":
    main()
