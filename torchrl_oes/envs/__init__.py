"""ManiSkill3 environments for TorchRL."""
from torchrl_oes.envs.chunking import ChunkedAction
from torchrl_oes.envs.maniskill import ManiSkillEnv, ManiSkillWrapper, make_maniskill_env, physx_gpu_library
from torchrl_oes.envs.scenes import SceneConfig, SceneScheduler

__all__ = [
    "ChunkedAction",
    "ManiSkillEnv", "ManiSkillWrapper", "make_maniskill_env", "physx_gpu_library", "SceneConfig",
    "SceneScheduler"]
