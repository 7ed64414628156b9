"""Online-ES on ManiSkill: SFT baseline -> online adaptation -> before/after evaluation.

Reads top to bottom: config -> SFT baseline (cached) -> envs (chunked ManiSkill env +
ActionScaling + TrajectoryPerturbation) -> Collector -> ReplayBuffer with SuccessRatioSampler ->
OnlineESLoss -> optimizer -> loop (collect until Omega fills, one update per Omega) -> evaluation.

    python recipes/oes_maniskill.py                 # embedded default (recipes/config/oes_maniskill.yaml)
    python recipes/oes_maniskill.py oes.num_updates=300 eval.final_episodes=400
    python recipes/oes_maniskill.py env.scenes.mode=pool          # 50-scene pool
    python recipes/oes_maniskill.py 'tasks=[PushCube-v1,PullCube-v1]'   # several tasks, one after another
"""
from __future__ import annotations

from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from torchrl_oes.online_es import run_online_es, run_online_es_tasks


@hydra.main(config_path="config", config_name="oes_maniskill", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    if not cfg.run_dir and cfg.oes.get("resume", False):
        # Hydra gives every launch a new output folder: there would be nothing to resume from
        raise ValueError(f"oes.resume={cfg.oes.resume} needs run_dir=<the interrupted run's folder>.")
    run_dir = Path(cfg.run_dir or hydra.core.hydra_config.HydraConfig.get().runtime.output_dir)
    if cfg.get("tasks"):
        result = run_online_es_tasks(cfg, run_dir=run_dir)
        print(result["table"])
        print(f"per-task bars: {result['plot']}\nper-task runs (curves, logs, checkpoints): {run_dir}/<task>")
        return
    summary = run_online_es(cfg, run_dir=run_dir)
    print(summary["table"])
    print(f"curve: {summary['plot']}\nlogs and checkpoint: {run_dir}")


if __name__ == "__main__":
    main()
