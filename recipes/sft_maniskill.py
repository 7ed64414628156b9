"""SFT recipe: flow-matching behaviour cloning of an action-chunk policy on ManiSkill demos.

Reads top to bottom in :func:`torchrl_oes.sft.train_sft` (demos -> ActionChunkTransform targets ->
FlowMatchingActor + FlowMatchingBCLoss/Adam -> periodic and final evaluation -> checkpoint); this
script is the Hydra entry point. Every field of the config is commented in
``recipes/config/sft_maniskill.yaml``; override on the command line::

    python recipes/sft_maniskill.py                                 # default (imperfect) baseline
    python recipes/sft_maniskill.py train.steps=200 eval.final_episodes=20
    python recipes/sft_maniskill.py demos.num_demos=100 train.steps=10000   # a strong policy

Outputs (Hydra run dir, ``outputs/<date>/<time>/``): ``actor.pt`` (weights, normalization, and
in ``extra`` env id / control mode / chunk size / horizon / config / final evaluation) and the
CSV logs (``loss/flow``, ``eval/success_once``, ``time/...``). The checkpoint is also
copied to the SFT cache (``torchrl_oes.sft.cache_path(cfg)``) for ``load_or_train_sft``.
Evaluate it again with ``python -m torchrl_oes.evaluation --checkpoint <run dir>/actor.pt``.
"""
from __future__ import annotations

import hydra
import torch
from omegaconf import DictConfig

from torchrl_oes.sft import train_sft, validate_config


@hydra.main(config_path="config", config_name="sft_maniskill", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)  # the CPU sim and the policy share a few cores
    validate_config(cfg)  # a bad field fails here, before demos or envs are built
    actor, checkpoint, results = train_sft(cfg)
    print(f"checkpoint: {checkpoint}")
    for name, res in results.items():
        lo, hi = res.success_once_ci
        print(f"final [{name}]: success_once {res.success_once:.3f} [{lo:.3f}, {hi:.3f}], "
              f"success_at_end {res.success_at_end:.3f} (n={res.num_episodes})")


if __name__ == "__main__":
    main()
