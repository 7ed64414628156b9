"""ManiSkill envs for TorchRL: specs, scenes, partial resets, chunks, collectors, bad input."""
from __future__ import annotations

import gymnasium as gym
import pytest
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import RandomPolicy, check_env_specs

from torchrl_oes.envs import ChunkedAction, ManiSkillEnv, ManiSkillWrapper, SceneConfig, make_maniskill_env
from torchrl_oes.envs.maniskill import STATE_RESTORE_CHECKED

CPU = dict(sim_backend="cpu", control_mode="pd_ee_delta_pos")


def _force_success_at(env: ManiSkillWrapper, step: int, *, only_then: bool = False) -> None:
    """Make the task report success at elapsed step ``step`` (and after, unless only_then)."""
    base = env._env.unwrapped
    original = base.evaluate

    def evaluate():
        info = original()
        steps = base.elapsed_steps
        hit = steps == step if only_then else steps >= step
        info["success"] = hit.reshape(info["success"].shape).to(info["success"].device)
        return info

    base.evaluate = evaluate


@pytest.mark.parametrize("env_id", ["PickCube-v1", "PushCube-v1"])
def test_check_env_specs(env_id):
    env = ManiSkillEnv(env_id, **CPU)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == (1, env.observation_spec["observation"].shape[-1])
    assert td["success"].dtype == torch.bool and td["scene_id"].shape == (1, 1)
    check_env_specs(TransformedEnv(ManiSkillEnv(env_id, **CPU), ChunkedAction(4)))
    env.close()


def test_obs_modes_state_dict_and_rgb():
    env = ManiSkillEnv("PickCube-v1", sim_backend="cpu", obs_mode="state_dict")
    check_env_specs(env)
    assert ("agent", "qpos") in env.observation_spec.keys(True, True)
    env = ManiSkillEnv("PickCube-v1", sim_backend="cpu", obs_mode="rgb")
    td = env.reset()
    rgb = td["sensor_data", "base_camera", "rgb"]
    assert rgb.dtype == torch.uint8 and rgb.shape[-1] == 3 and rgb.shape[0] == 1
    check_env_specs(env)


def test_from_pixels_maps_one_camera_to_pixels():
    state = ManiSkillEnv("PushCube-v1", scenes=0, **CPU)
    env = ManiSkillEnv("PushCube-v1", scenes=0, from_pixels=True, **CPU)
    check_env_specs(env)
    td = env.reset()
    assert td["pixels"].dtype == torch.uint8 and td["pixels"].shape == (1, 128, 128, 3)
    assert "sensor_data" not in td.keys() and "sensor_param" not in td.keys()
    # "observation" is the flat state, as in obs_mode="state": a state policy runs unchanged
    torch.testing.assert_close(td["observation"], state.reset()["observation"])
    frames = env.rollout(6)["next", "pixels"]
    assert (frames[:, -1].float() - td["pixels"].float()).abs().mean() > 0.5  # the arm moved in the picture
    only = ManiSkillEnv("PushCube-v1", from_pixels=True, pixels_only=True, **CPU)
    check_env_specs(only)
    assert "observation" not in only.reset().keys() and "pixels" in only.observation_spec.keys()
    # CPU workers stack their frames into the batch, chunks included
    batched = make_maniskill_env("PushCube-v1", num_envs=2, parallel=False, chunk_size=4, from_pixels=True, **CPU)
    assert batched.rollout(2, break_when_any_done=False)["next", "pixels"].shape == (2, 2, 128, 128, 3)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(obs_mode="state", from_pixels=True), "observes no camera"),
        (dict(obs_mode="rgb", from_pixels=True), "no flat state"),
        (dict(from_pixels=True, camera="hand_camera"), "not one of the task's cameras"),
        (dict(pixels_only=True), "options of from_pixels"),
    ],
)
def test_from_pixels_bad_config(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ManiSkillEnv("PushCube-v1", **CPU, **kwargs)


def test_reset_seed_seeds_the_scene_draws_and_other_kwargs_are_refused():
    a = ManiSkillEnv("PushCube-v1", scenes="random", **CPU)
    b = ManiSkillEnv("PushCube-v1", scenes="random", **CPU)
    b.set_seed(7)
    torch.testing.assert_close(a.reset(seed=7)["observation"], b.reset()["observation"])
    torch.testing.assert_close(a.reset()["observation"], b.reset()["observation"])  # and go on alike
    with pytest.raises(TypeError, match=r"unsupported keyword arguments \['options'\]"):
        a.reset(options={"env_idx": [0]})


def test_fixed_scene_same_initial_observation():
    env = ManiSkillEnv("PickCube-v1", scenes=7, **CPU)
    first = env.reset()["observation"]
    env.rollout(3, RandomPolicy(env.action_spec))
    again = env.reset()
    assert torch.equal(first, again["observation"])
    assert again["scene_seed"].item() == 7 and again["scene_id"].item() == 0
    other = ManiSkillEnv("PickCube-v1", scenes=8, **CPU).reset()["observation"]
    assert not torch.equal(first, other)
    # the raw ManiSkill env reset with the same seed gives the same observation
    raw = gym.make("PickCube-v1", **CPU)
    obs, _ = raw.reset(seed=7)
    assert torch.equal(obs, first)


@pytest.mark.parametrize("env_id", sorted(STATE_RESTORE_CHECKED))
def test_state_restore_matches_seeded_reset(env_id):
    # the tasks listed in STATE_RESTORE_CHECKED (scene_reset="state" warns for any other)
    by_seed = ManiSkillEnv(env_id, scenes=SceneConfig(mode="pool", num_scenes=3), **CPU)
    by_state = ManiSkillEnv(
        env_id, scenes=SceneConfig(mode="pool", num_scenes=3), scene_reset="state", **CPU
    )
    actions = torch.Generator().manual_seed(0)
    for _ in range(4):
        a, b = by_seed.reset(), by_state.reset()
        assert a["scene_id"].item() == b["scene_id"].item()
        torch.testing.assert_close(a["observation"], b["observation"], atol=1e-5, rtol=0)
        for _ in range(3):  # and the episode goes on alike: reward and success from the same goal
            action = 2 * torch.rand(by_seed.action_spec.shape, generator=actions) - 1
            a = by_seed.step(a.set("action", action))["next"]
            b = by_state.step(b.set("action", action.clone()))["next"]
            torch.testing.assert_close(a["observation"], b["observation"], atol=1e-4, rtol=0)
            torch.testing.assert_close(a["reward"], b["reward"], atol=1e-4, rtol=0)
            assert torch.equal(a["success"], b["success"])


def test_pool_cycles_and_random_pool_is_seeded():
    env = ManiSkillEnv("PushCube-v1", scenes={"mode": "pool", "seed": 10, "num_scenes": 3}, **CPU)
    ids = [env.reset()["scene_id"].item() for _ in range(7)]
    assert ids == [0, 1, 2, 0, 1, 2, 0]
    seeds = [env.reset()["scene_seed"].item() for _ in range(3)]
    assert sorted(seeds) == [10, 11, 12]

    def draws(seed):
        e = ManiSkillEnv("PushCube-v1", scenes=dict(mode="pool", num_scenes=50, order="random"), **CPU)
        e.set_seed(seed)
        return [e.reset()["scene_id"].item() for _ in range(8)]

    assert draws(1) == draws(1)
    assert draws(1) != draws(2)


@pytest.mark.parametrize("kwargs, error, match", [
    ({"seeds": [5, 6]}, ValueError, "lists a pool's seeds, but mode='random'"),
    ({"mode": "fixed", "seeds": [5, 6]}, ValueError, "mode='fixed'"),
    ({"mode": "pool", "seeds": "123"}, TypeError, "sequence of int seeds"),
    ({"mode": "pool", "seeds": [1.9]}, TypeError, "sequence of int seeds"),
    ({"mode": "pool", "num_scenes": 2.7}, TypeError, "num_scenes must be an int"),
    ({"mode": "fixed", "seed": True}, TypeError, "seed must be an int"),
])
def test_scene_config_refuses_fields_it_would_drop_or_truncate(kwargs, error, match):
    with pytest.raises(error, match=match):
        SceneConfig(**kwargs)
    assert SceneConfig(mode="pool", seeds=[5, 6]).pool == [5, 6]


def test_random_scenes_reproducible_from_seed():
    def first_obs(seed):
        e = ManiSkillEnv("PushCube-v1", scenes="random", **CPU)
        e.set_seed(seed)
        return torch.cat([e.reset()["observation"] for _ in range(3)])

    a, b, c = first_obs(0), first_obs(0), first_obs(1)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert not torch.equal(a[0], a[1])  # fresh scene at each reset


def test_parallel_workers_spread_a_cycled_pool():
    env = make_maniskill_env(
        "PushCube-v1", num_envs=2, parallel=False, scenes=dict(mode="pool", num_scenes=4), **CPU
    )
    assert env.reset()["scene_id"].view(-1).tolist() == [0, 1]
    assert env.reset()["scene_id"].view(-1).tolist() == [2, 3]
    env.close()


def test_num_workers_returns_a_parallel_env_as_gymenv_does():
    env = ManiSkillEnv(
        env_name="PushCube-v1", num_workers=2, scenes=dict(mode="pool", num_scenes=4), **CPU
    )
    assert isinstance(env, ParallelEnv) and env.batch_size == (2,)
    assert env.reset()["scene_id"].view(-1).tolist() == [0, 1]  # the pool spread over workers
    assert env.reset()["scene_id"].view(-1).tolist() == [2, 3]
    td = env.rollout(3, break_when_any_done=False)  # resets first: back to scenes 0 / 1
    assert td["next", "scene_id"].shape == (2, 3, 1) and td["action"].shape[:2] == (2, 3)
    assert td["next", "scene_id"][:, -1].view(-1).tolist() == [0, 1]
    env.close()
    single = ManiSkillEnv(env_name="PushCube-v1", num_workers=1, **CPU)
    assert not isinstance(single, ParallelEnv) and single.env_name == single.env_id == "PushCube-v1"
    single.close()


@pytest.mark.parametrize(
    "args, kwargs, error, match",
    [
        ((), {}, TypeError, "needs a task id"),
        (("PushCube-v1",), {"env_name": "PushCube-v1"}, TypeError, "task id more than once"),
        ((), {"env_id": "PushCube-v1", "env_name": "PickCube-v1", "num_workers": 2}, TypeError, "more than once"),
        ((3,), {}, TypeError, "must be a str"),
        (("PushCub-v1",), {"num_workers": 2}, ValueError, "Unknown ManiSkill env id"),
        (("PushCube-v1",), {"num_workers": 2, "num_envs": 2}, ValueError, "num_envs=2 on ManiSkill's CPU sim"),
        (("PushCube-v1",), {"num_workers": 2, "obs_mode": "bogus"}, ValueError, "obs_mode"),
        (("PushCube-v1",), {"num_workers": 2.0}, TypeError, "num_workers must be an int"),
        (("PushCube-v1",), {"num_workers": 0}, ValueError, "num_workers must be >= 1"),
        (("PushCube-v1",), {"num_workers": 2, "batch_size": [1]}, TypeError, "drop batch_size"),
    ],
)
def test_task_id_and_num_workers_bad_input_before_any_worker_starts(args, kwargs, error, match):
    kwargs = {"sim_backend": "cpu", **kwargs}
    with pytest.raises(error, match=match):
        ManiSkillEnv(*args, **kwargs)


def test_partial_reset_serial_env():
    env = make_maniskill_env("PushCube-v1", num_envs=2, parallel=False, scenes=3, **CPU)
    assert isinstance(env, SerialEnv) and env.batch_size == (2,)
    td = env.reset()
    td["action"] = torch.full((2, 4), 0.5)
    td = env.step(td)
    moved = td["next", "observation"].clone()
    assert not torch.equal(moved[0], td["observation"][0])
    reset_td = td["next"].clone()
    reset_td["_reset"] = torch.tensor([[True], [False]])
    out = env.reset(reset_td)
    assert torch.equal(out["observation"][0], td["observation"][0])  # back to the scene's start
    assert torch.equal(out["observation"][1], moved[1])  # untouched
    env.close()


def test_chunk_success_mid_chunk_stops_the_chunk():
    base = ManiSkillEnv("PushCube-v1", scenes=0, **CPU)
    _force_success_at(base, 3)
    env = TransformedEnv(base, ChunkedAction(8))
    td = env.reset()
    td["action"] = torch.zeros(1, 8, 4)
    td = env.step(td)
    assert td["next", "success"].item() and td["next", "done"].item()
    assert td["next", "terminated"].item()
    assert int(base._env.unwrapped.elapsed_steps) == 3  # the 5 remaining actions never ran


def test_chunk_done_mid_chunk_no_action_runs_into_next_episode():
    env = make_maniskill_env("PushCube-v1", scenes=0, chunk_size=8, max_episode_steps=20, **CPU)
    base = env.base_env._env.unwrapped
    td = env.reset()
    policy = RandomPolicy(env.action_spec)
    rollout = env.rollout(6, policy, break_when_any_done=False)
    done = rollout["next", "done"].view(-1)
    truncated = rollout["next", "truncated"].view(-1)
    # 20-step horizon, 8-step chunks: the 3rd chunk ends after 4 actions
    assert done.tolist() == [False, False, True, False, False, True]
    assert truncated.tolist() == done.tolist()
    # after the reset the new episode counts from 0: 6 chunks = 2 episodes of 20 steps exactly
    assert int(base.elapsed_steps) == 20
    assert td["observation"].shape == rollout["observation"][:, 0].shape  # the reset's output


def test_chunk_wrong_length_is_a_clear_error():
    env = make_maniskill_env("PushCube-v1", chunk_size=8, **CPU)
    td = env.reset()
    td["action"] = torch.zeros(1, 5, 4)
    with pytest.raises(ValueError, match=r"\[\*batch, 8, action_dim\]"):
        env.step(td)


def test_ignore_terminations_success_once_and_at_end():
    base = ManiSkillEnv("PushCube-v1", scenes=0, ignore_terminations=True, max_episode_steps=6, **CPU)
    _force_success_at(base, 2, only_then=True)
    check_env_specs(base)
    roll = base.rollout(6, RandomPolicy(base.action_spec), break_when_any_done=False)
    nxt = roll["next"]
    assert not nxt["terminated"].any()
    assert nxt["success"].view(-1).tolist() == [False, True, False, False, False, False]
    assert nxt["success_once"].view(-1).tolist() == [False, True, True, True, True, True]
    assert not nxt["success_at_end"][..., -1, :].any() and nxt["done"][..., -1, :].all()


def test_collector_and_multiprocess_collector():
    env = ManiSkillEnv("PushCube-v1", **CPU)
    policy = RandomPolicy(env.action_spec)
    collector = Collector(env, policy, frames_per_batch=20, total_frames=40)
    batches = list(collector)
    assert len(batches) == 2 and batches[0].numel() == 20
    assert ("collector", "traj_ids") in batches[0].keys(True)
    collector.shutdown()

    def make():
        return make_maniskill_env("PushCube-v1", chunk_size=4, max_episode_steps=12, **CPU)

    spec = make().action_spec
    multi = MultiSyncCollector([make, make], RandomPolicy(spec), frames_per_batch=12, total_frames=24)
    n = 0
    for batch in multi:
        assert batch["action"].shape[-2:] == (4, 4)
        assert batch["next", "done"].any()  # 12-step horizon / 4-step chunks: an episode ends
        n += batch.numel()
    multi.shutdown()
    assert n >= 24


def test_unknown_env_id():
    with pytest.raises(ValueError, match="Unknown ManiSkill env id 'PickCub-v1'.*PickCube-v1"):
        ManiSkillEnv("PickCub-v1", sim_backend="cpu")


def test_cpu_sim_rejects_num_envs_above_one():
    with pytest.raises(ValueError, match=r"num_envs=4 on ManiSkill's CPU sim.*make_maniskill_env\(\.\.\., num_envs=N\)"):
        ManiSkillEnv("PushCube-v1", num_envs=4, sim_backend="cpu")
    # the worker placement is make_maniskill_env's own: given by hand it would skip scenes
    with pytest.raises(TypeError, match=r"sets \['num_workers'\] itself.*num_envs=N"):
        make_maniskill_env("PushCube-v1", num_workers=2, sim_backend="cpu")
    raw = gym.make("PushCube-v1", sim_backend="cpu")
    with pytest.raises(ValueError, match="num_workers >= 1"):
        ManiSkillWrapper(raw, num_workers=0)


def test_wrong_action_shape_and_nan_action():
    env = ManiSkillEnv("PushCube-v1", **CPU)
    td = env.reset()
    td["action"] = torch.zeros(1, 3)
    with pytest.raises(ValueError, match=r"action has shape \(1, 3\), expected \(1, 4\)"):
        env.step(td)
    td["action"] = torch.zeros(1, 8, 4)
    with pytest.raises(ValueError, match="chunk_size=H"):
        env.step(td)
    td["action"] = torch.tensor([[0.0, float("nan"), 0.0, 0.0]])
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(td)


def test_bad_config():
    with pytest.raises(ValueError, match="SceneConfig.mode"):
        ManiSkillEnv("PushCube-v1", scenes="sometimes", **CPU)
    raw = gym.make("PushCube-v1", sim_backend="cpu")
    with pytest.raises(ValueError, match="batch_size=\\(2,\\) does not match"):
        ManiSkillWrapper(raw, batch_size=[2])
    with pytest.raises(ValueError, match="does not match the ManiSkill simulator's device"):
        ManiSkillWrapper(raw, device="meta")
    with pytest.raises(ValueError, match="chunk_size must be a positive integer"):
        ChunkedAction(0)


def test_gpu_sim_without_physx_gpu_library_fails_before_work(monkeypatch, tmp_path):
    from torchrl_oes.envs import maniskill, physx_gpu_library

    # a CUDA machine whose home has no ~/.sapien/physx/<version>/libPhysXGpu_64.so (the download
    # SAPIEN would start from inside gym.make)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    path, ready = physx_gpu_library()
    assert not ready and path.is_relative_to(tmp_path) and path.name == "libPhysXGpu_64.so"
    with pytest.raises(RuntimeError, match="PhysX GPU library is missing .*libPhysXGpu_64.so"):
        maniskill._resolve_backend("physx_cuda")
    with pytest.raises(RuntimeError, match="PhysX GPU library is missing"):
        ManiSkillEnv("PushCube-v1", num_envs=4, sim_backend="gpu")
    with pytest.warns(UserWarning, match="using the CPU sim"):
        assert maniskill._resolve_backend("auto") == "physx_cpu"
    path.parent.mkdir(parents=True)
    path.touch()  # the library in place: the GPU sim is chosen (resolution only, no env built)
    assert physx_gpu_library()[1]
    assert maniskill._resolve_backend("auto") == "physx_cuda"
    assert maniskill._resolve_backend("physx_cuda") == "physx_cuda"


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA for ManiSkill's GPU sim")
def test_gpu_batched_env_partial_reset_and_fixed_scene():
    env = ManiSkillEnv("PickCube-v1", num_envs=16, sim_backend="physx_cuda", scenes=3)
    assert env.device.type == "cuda" and env.batch_size == (16,)
    check_env_specs(env)
    td = env.reset()
    obs0 = td["observation"].clone()
    assert torch.allclose(obs0, obs0[:1].expand_as(obs0), atol=1e-5)  # one fixed scene on all rows
    td["action"] = env.action_spec.rand()
    td = env.step(td)["next"]
    mask = torch.zeros(16, 1, dtype=torch.bool, device=env.device)
    mask[::2] = True
    td["_reset"] = mask
    out = env.reset(td)
    torch.testing.assert_close(out["observation"][::2], obs0[::2], atol=1e-4, rtol=0)
    assert not torch.allclose(out["observation"][1::2], obs0[1::2])
