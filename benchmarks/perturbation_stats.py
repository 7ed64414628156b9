"""What the Online-ES loss sees as ``τ̂ - τ``: clipping statistics of the SFT policy's perturbed chunks.

Rolls the recipe's SFT policy (cached; ``recipes/config/oes_maniskill.yaml``) out on the recipe's
rollout env with ``TrajectoryPerturbation`` and prints, over all collected chunks: the range of the
normalized chunk ``τ``, the share of entries outside the clip bounds before and after the noise, and
for ``executed - τ`` (what ``oes.target=executed`` regresses onto) and ``perturbed - τ``
(``oes.target=perturbed``): the per-dimension mean in units of σ and the overall std. With
``target=executed`` a policy output outside the bounds turns ``τ̂ - τ`` into a clipping
correction that does not average to zero.

    python benchmarks/perturbation_stats.py                    # 8 episodes, sigma = 0.05 (the small-Omega runs')
    python benchmarks/perturbation_stats.py --episodes 40 --sigma 0.1
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--sigma", type=float, default=None, help="default: 0.05, the small-Omega runs' sigma")
    p.add_argument("--seed", type=int, default=0,
                   help="seeds the scenes, the latents and the noise (the perturbation's seed, oes.seed)")
    p.add_argument("overrides", nargs="*", help="Hydra overrides of oes_maniskill (e.g. sft.train.steps=500)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from hydra import compose, initialize_config_dir

    from torchrl_oes.envs import make_maniskill_env
    from torchrl_oes.evaluation import add_action_scaling
    from torchrl_oes.online_es import SMALL_OMEGA_OVERRIDES, _make_perturbation, _scenes
    from torchrl_oes.sft import load_or_train_sft

    # the measured setting (sigma = 0.05 of the small-Omega runs) unless --sigma / overrides say otherwise
    # oes.seed seeds the perturbation's noise (TrajectoryPerturbation(seed=oes.seed); env.set_seed does
    # not reach transforms); its default 0 is --seed's. The env is the recipe's with one serial env:
    # env.num_envs / env.parallel / oes.mirrored / oes.success are not used here
    overrides = ["logger.progress=false", *SMALL_OMEGA_OVERRIDES, f"oes.seed={args.seed}", *args.overrides]
    if args.sigma is not None:
        overrides.append(f"oes.sigma={args.sigma}")
    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base="1.3"):
        cfg = compose(config_name="oes_maniskill", overrides=overrides)
    actor, _, _ = load_or_train_sft(cfg.sft, run_dir=ROOT / "outputs" / "perturbation_stats" / "sft", overwrite=True)
    torch.manual_seed(args.seed)
    env = make_maniskill_env(
        cfg.sft.env.env_id, num_envs=1, chunk_size=actor.chunk_size, parallel=False,
        scenes=_scenes(cfg), control_mode=cfg.sft.env.control_mode,
        max_episode_steps=int(cfg.env.max_episode_steps), sim_backend=cfg.env.sim_backend,
    )
    env = add_action_scaling(env, actor)
    perturbation = _make_perturbation(cfg)
    env.append_transform(perturbation)
    env.set_seed(args.seed)
    steps = -(-int(cfg.env.max_episode_steps) // actor.chunk_size)
    with torch.no_grad():
        data = torch.cat([env.rollout(steps, actor, break_when_any_done=True).reshape(-1)
                          for _ in range(args.episodes)])
    env.close()
    sigma = float(cfg.oes.sigma)
    tau = data["action"]
    executed = data["next", perturbation.executed_key]
    perturbed = data["next", perturbation.perturbed_key]
    low, high = perturbation.low.to(tau.dtype), perturbation.high.to(tau.dtype)  # the clip bounds

    def outside(x):
        return float(((x < low) | (x > high)).float().mean())

    out = {
        "chunks": int(tau.shape[0]), "sigma": sigma,
        "tau_min": float(tau.min()), "tau_max": float(tau.max()),
        "frac_tau_out_of_bounds": outside(tau), "frac_perturbed_out_of_bounds": outside(perturbed),
        "frac_clipped_per_dim": ((perturbed - executed).abs() > 1e-6).float().mean(dim=(0, 1)).tolist(),
    }
    for name, chunk in (("executed", executed), ("perturbed", perturbed)):
        diff = chunk - tau
        out[f"{name}_mean_over_sigma_per_dim"] = (diff.mean(dim=(0, 1)) / sigma).tolist()
        out[f"{name}_std"] = float(diff.std())
    print(f"{out['chunks']} chunks of {args.episodes} episodes, sigma = {sigma}")
    print(f"normalized chunk range [{out['tau_min']:.2f}, {out['tau_max']:.2f}]; entries outside the clip bounds: "
          f"tau {out['frac_tau_out_of_bounds']:.4f}, tau + eps {out['frac_perturbed_out_of_bounds']:.4f}")
    print("clipped share per action dim: " + " ".join(f"{v:.4f}" for v in out["frac_clipped_per_dim"]))
    for name in ("executed", "perturbed"):
        means = " ".join(f"{v:+.3f}" for v in out[f"{name}_mean_over_sigma_per_dim"])
        print(f"{name:9s} - tau: mean / sigma per dim {means}; std {out[f'{name}_std']:.4f} (sigma {sigma})")
    return out


if __name__ == "__main__":
    main()
