"""ManiSkill env inputs that used to be accepted and fail later: each now gets one clear error up
front (multi-agent tasks, ManiSkill's CPUGymWrapper, device names, gym_kwargs, num_envs, a missing
mani_skill), and the specs come from the outermost gymnasium wrapper."""
from __future__ import annotations

import gymnasium as gym
import pytest
import torch
from torchrl.data import Bounded, Unbounded
from torchrl.envs.utils import check_env_specs

from torchrl_oes.envs import ManiSkillEnv, ManiSkillWrapper, make_maniskill_env
from torchrl_oes.envs import maniskill as ms
from torchrl_oes.testing import FakeManiSkillEnv

CPU = dict(sim_backend="cpu", max_episode_steps=5)


def test_multi_agent_dict_action_space_is_refused():
    with pytest.raises(ValueError, match=r"Dict action space.*FlattenActionSpaceWrapper"):
        ManiSkillEnv("TwoRobotPickCube-v1", **CPU)
    fake = FakeManiSkillEnv(2)
    fake.single_action_space = gym.spaces.Dict(
        {"a": fake.single_action_space, "b": fake.single_action_space}
    )
    with pytest.raises(ValueError, match=r"Dict action space .*\['a', 'b'\].*FlattenActionSpaceWrapper"):
        ManiSkillWrapper(fake)


def test_specs_come_from_the_outermost_wrapper():
    from mani_skill.utils.wrappers import FlattenActionSpaceWrapper

    flat = FlattenActionSpaceWrapper(gym.make("TwoRobotPickCube-v1", **CPU))
    env = ManiSkillWrapper(flat, scenes=0)
    assert not isinstance(env.action_spec, ms.Composite)
    assert env.action_spec.shape == (1, flat.single_action_space.shape[0])
    assert env.observation_spec["observation"].shape == (1, flat.unwrapped.single_observation_space.shape[0])
    check_env_specs(env)
    td = env.rollout(3)
    assert td["action"].shape == (1, 3, flat.single_action_space.shape[0])
    env.close()
    # a task without such a wrapper: the spaces of the outermost wrapper are the sim's
    plain = gym.make("PushCube-v1", **CPU)
    env = ManiSkillWrapper(plain)
    base = plain.unwrapped
    act, obs = base.single_action_space, base.single_observation_space
    spec = env.action_spec
    assert isinstance(spec, Bounded) and spec.shape == (1, *act.shape) and spec.dtype == torch.float32
    torch.testing.assert_close(spec.space.low, torch.as_tensor(act.low).expand(1, *act.shape))
    torch.testing.assert_close(spec.space.high, torch.as_tensor(act.high).expand(1, *act.shape))
    obs_spec = env.observation_spec["observation"]
    assert obs_spec.shape == (1, *obs.shape) and obs_spec.dtype == torch.float32
    assert not torch.isfinite(torch.as_tensor(obs.low)).all()  # ManiSkill's state space is unbounded
    assert isinstance(obs_spec, Unbounded)
    env.close()


def test_cpu_gym_wrapper_is_refused():
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    inner = gym.make("PushCube-v1", **CPU)
    for env in (CPUGymWrapper(inner), gym.wrappers.RecordEpisodeStatistics(CPUGymWrapper(inner))):
        with pytest.raises(TypeError, match=r"CPUGymWrapper.*plain gym\.make env"):
            ManiSkillWrapper(env)
    inner.close()


@pytest.mark.parametrize("device", ["cpu", "cpu:0", torch.device("cpu", 0)])
def test_device_names_of_the_sim_device_are_accepted(device):
    env = ManiSkillWrapper(FakeManiSkillEnv(2), device=device)
    assert env.device == torch.device("cpu")
    assert env.rollout(2).device == torch.device("cpu")


@pytest.mark.parametrize("device", ["cuda", "cuda:0"])
def test_cuda_device_for_a_cpu_sim_is_the_mismatch_error(device):
    # with or without CUDA on this machine: the sim is on the CPU
    with pytest.raises(ValueError, match=r"does not match the ManiSkill simulator's device cpu"):
        ManiSkillWrapper(FakeManiSkillEnv(2), device=device)


@pytest.mark.parametrize(
    "gym_kwargs, kwargs, key",
    [
        ({"obs_mode": "state_dict"}, {}, "obs_mode"),
        ({"obs_mode": "state"}, {"obs_mode": "rgb"}, "obs_mode"),
        ({"num_envs": 2}, {}, "num_envs"),
        ({"sim_backend": "gpu"}, {}, "sim_backend"),
        ({"control_mode": "pd_joint_pos"}, {"control_mode": "pd_ee_delta_pos"}, "control_mode"),
        ({"max_episode_steps": 7}, {}, "max_episode_steps"),
        ({"render_mode": "rgb_array"}, {"render_mode": "human"}, "render_mode"),
        ({"reward_mode": "dense"}, {"reward_mode": "sparse"}, "reward_mode"),
    ],
)
def test_gym_kwargs_set_by_the_wrapper_are_refused(gym_kwargs, kwargs, key):
    match = rf"gym_kwargs sets {key}=.*pass {key}=.* as a keyword argument"
    with pytest.raises(ValueError, match=match):
        ManiSkillEnv("PushCube-v1", gym_kwargs=gym_kwargs, **{**CPU, **kwargs})
    # the CPU workers of make_maniskill_env start lazily: the check runs at construction
    with pytest.raises(ValueError, match=match):
        make_maniskill_env("PushCube-v1", num_envs=2, parallel=False, gym_kwargs=gym_kwargs,
                           **{**CPU, **kwargs})


def test_gym_kwargs_equal_to_the_wrappers_or_not_set_by_it_are_kept():
    env = ManiSkillEnv(
        "PushCube-v1",
        control_mode="pd_ee_delta_pos",
        gym_kwargs={"obs_mode": "state", "num_envs": 1, "sim_backend": "cpu",
                    "control_mode": "pd_ee_delta_pos"},
        **CPU,
    )
    assert env.unwrapped.obs_mode == "state" and env.unwrapped.control_mode == "pd_ee_delta_pos"
    env.close()
    env = ManiSkillEnv("PushCube-v1", gym_kwargs={"control_mode": "pd_joint_pos"}, **CPU)
    assert env.unwrapped.control_mode == "pd_joint_pos"
    env.close()


@pytest.mark.parametrize(
    "num_envs, error, match",
    [
        (0, ValueError, r"num_envs must be >= 1, got 0\."),
        (-1, ValueError, r"num_envs must be >= 1, got -1\."),
        (True, TypeError, r"num_envs must be an int >= 1, got True\."),
        (2.0, TypeError, r"num_envs must be an int >= 1, got 2\.0\."),
    ],
)
def test_make_maniskill_env_validates_num_envs(num_envs, error, match):
    with pytest.raises(error, match=match):
        make_maniskill_env("PushCube-v1", num_envs=num_envs, parallel=False, **CPU)


@pytest.mark.parametrize("num_envs", [1, 2])
def test_make_maniskill_env_without_mani_skill(monkeypatch, num_envs):
    def missing():
        raise ModuleNotFoundError("No module named 'mani_skill'")

    monkeypatch.setattr(ms, "_has_maniskill", False)
    monkeypatch.setattr(ms, "_registered_envs", missing)
    with pytest.raises(ImportError, match=r"mani_skill is not installed: pip install mani-skill"):
        make_maniskill_env("PushCube-v1", num_envs=num_envs, parallel=False, **CPU)


def test_a_task_without_success_runs_without_the_entry():
    """ManiSkill's DM-control ports (e.g. MS-CartpoleBalance-v1) define no ``success``: the env
    runs without that entry; ignore_terminations, which reports success_once from it, is refused."""
    env = ManiSkillEnv("MS-CartpoleBalance-v1", scenes=0, **CPU)
    check_env_specs(env)
    rollout = env.rollout(3)
    assert "success" not in rollout["next"].keys() and "fail" in rollout["next"].keys()
    env.close()
    with pytest.raises(ValueError, match=r"no 'success' entry.*ignore_terminations=False"):
        ManiSkillEnv("MS-CartpoleBalance-v1", ignore_terminations=True, **CPU)
