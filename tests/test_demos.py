"""Motion-planning demos (torchrl_oes.demos): generation, conversion, loading, caching (CPU sim)."""
import json

import pytest
import torch

from torchrl_oes import demos as D

ENV_ID = "PushCube-v1"
CM = "pd_ee_delta_pos"


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("demo_cache")


@pytest.fixture(scope="module")
def demos(cache_dir):
    return D.generate_demos(ENV_ID, 3, seed=0, control_mode=CM, cache_dir=cache_dir, progress=False)


def test_keys_shapes_dtypes(demos):
    td = demos.data
    n = td.batch_size[0]
    assert not demos.from_cache
    assert n == sum(demos.meta["episode_lengths"]) and len(demos.meta["episode_lengths"]) == 3
    assert td["observation"].dtype == torch.float32 and td["observation"].shape == (n, 35)
    assert td["next", "observation"].shape == (n, 35)
    assert td["action"].dtype == torch.float32 and td["action"].shape == (n, 4)
    # pd_ee_delta_pos actions are normalized to [-1, 1] by ManiSkill
    assert td["action"].abs().max() <= 1.0 + 1e-6
    for k in [("next", "done"), ("next", "terminated"), ("next", "success")]:
        assert td[k].dtype == torch.bool and td[k].shape == (n, 1), k
    for k in ["episode", "step", ("collector", "traj_ids")]:
        assert td[k].dtype == torch.int64 and td[k].shape == (n,), k
    assert td["scene_seed"].shape == (n, 1)
    assert torch.equal(td["collector", "traj_ids"], td["episode"])
    assert td["episode"].unique().tolist() == [0, 1, 2]
    # next obs of step t is the obs of step t+1 within an episode
    same = td["episode"][1:] == td["episode"][:-1]
    assert torch.equal(td["next", "observation"][:-1][same], td["observation"][1:][same])

    m = demos.meta
    assert m["env_id"] == ENV_ID and m["control_mode"] == CM and m["obs_mode"] == "state"
    assert m["seeds"] == [0, 1, 2] and m["num_failed_plans"] == 0 and m["num_failed_conversions"] == 0
    assert m["max_episode_length"] == max(m["episode_lengths"])


def test_episodes_end_done_and_successful(demos):
    td = demos.data
    for i, length in enumerate(demos.meta["episode_lengths"]):
        ep = demos.episode(i)
        assert ep.batch_size[0] == length
        assert torch.equal(ep["step"], torch.arange(length))
        assert ep["next", "done"][-1].item() and not ep["next", "done"][:-1].any()
        assert ep["next", "success"][-1].item()
        assert (ep["scene_seed"] == demos.meta["seeds"][i]).all()
    assert td["next", "done"].sum() == 3


def test_obs_match_fresh_env_and_open_loop_replay_succeeds(demos):
    # replay the stored ee-delta actions open loop from the seed in a fresh env
    res = D.verify_demos(demos, [0])
    assert res[0]["success_at_end"]
    assert res[0]["obs0_max_abs_diff"] == 0.0
    assert res[0]["obs_max_abs_diff"] < 1e-4


def test_second_call_hits_cache(demos, cache_dir, monkeypatch):
    path = cache_dir / D.cache_key(ENV_ID, 3, 0, CM, "state")
    assert demos.path == path and (path / "meta.json").exists()
    assert json.loads((path / "meta.json").read_text())["seeds"] == [0, 1, 2]
    assert not list(cache_dir.glob(".tmp-*"))  # temp folder renamed away

    def boom(*a, **k):
        raise AssertionError("the planner must not run on a cache hit")

    monkeypatch.setitem(D.SUPPORTED_TASKS, ENV_ID, boom)
    again = D.generate_demos(ENV_ID, 3, seed=0, control_mode=CM, cache_dir=cache_dir, progress=False)
    assert again.from_cache
    assert again.meta == demos.meta
    assert (again.data == demos.data).all()


def test_failed_plan_is_skipped_and_counted(cache_dir, monkeypatch):
    real = D.SUPPORTED_TASKS[ENV_ID]

    def flaky(env, seed=None, debug=False, vis=False):
        if seed == 11:
            env.reset(seed=seed)
            return -1
        return real(env, seed=seed, debug=debug, vis=vis)

    monkeypatch.setitem(D.SUPPORTED_TASKS, ENV_ID, flaky)
    d = D.generate_demos(ENV_ID, 2, seed=10, control_mode=CM, cache_dir=cache_dir, progress=False)
    assert d.meta["seeds"] == [10, 12]
    assert d.meta["num_failed_plans"] == 1 and d.meta["failed_plans"][0]["seed"] == 11
    assert d.meta["num_attempts"] == 3
    assert d.data["next", "done"].sum() == 2


def test_failed_conversion_is_skipped_counted_and_refilled(cache_dir, monkeypatch):
    # pretend ManiSkill's replay tool could not convert seed 21: it is dropped, counted, and a second
    # planning round fills the gap with the next seed
    real = D._read_h5

    def drop_21(path):
        out = real(path)
        out.pop(21, None)
        return out

    monkeypatch.setattr(D, "_read_h5", drop_21)
    d = D.generate_demos(ENV_ID, 2, seed=20, control_mode=CM, cache_dir=cache_dir, progress=False)
    assert d.meta["seeds"] == [20, 22]
    assert d.meta["num_failed_conversions"] == 1 and d.meta["failed_conversions"] == [21]
    assert d.meta["num_failed_plans"] == 0 and d.meta["num_attempts"] == 3


def test_gives_up_after_max_attempts(tmp_path, monkeypatch):
    def never(env, seed=None, debug=False, vis=False):
        raise RuntimeError("no plan")

    monkeypatch.setitem(D.SUPPORTED_TASKS, ENV_ID, never)
    with pytest.raises(D.DemoGenerationError, match="0/2 demos after trying 3 seeds"):
        D.generate_demos(ENV_ID, 2, control_mode=CM, cache_dir=tmp_path, max_attempts=3, progress=False)
    assert not any(tmp_path.iterdir())  # nothing half-written in the cache


def test_unknown_env_id(tmp_path):
    with pytest.raises(ValueError, match="Supported tasks: .*PickCube-v1.*PushCube-v1.*StackCube-v1"):
        D.generate_demos("NoSuchTask-v0", 1, cache_dir=tmp_path)
    assert {"PickCube-v1", "PushCube-v1", "StackCube-v1"} <= set(D.SUPPORTED_TASKS)


def test_a_damaged_cache_entry_is_not_handed_back(demos, cache_dir, monkeypatch):
    # an entry whose data file was cut short or deleted (an interrupted copy) would load with zeros
    path = cache_dir / D.cache_key(ENV_ID, 3, 0, CM, "state")
    assert D._valid_cache(path) and json.loads((path / "meta.json").read_text())["files"]
    data = next(f for f in sorted((path / "td").rglob("*.memmap")))
    original = data.read_bytes()
    try:
        data.write_bytes(original[:8])
        assert not D._valid_cache(path)
        data.unlink()
        assert not D._valid_cache(path)
    finally:
        data.write_bytes(original)
    assert D._valid_cache(path)
    # an entry made by another mani_skill / sapien / mplib / numpy is made again
    meta = json.loads((path / "meta.json").read_text())
    assert meta["packages"] == D._stack_versions() and set(meta["packages"]) == set(D._DEMO_STACK)
    (path / "meta.json").write_text(json.dumps({**meta, "packages": {**meta["packages"], "mplib": "0.0.0"}}))
    try:
        assert not D._valid_cache(path)
    finally:
        (path / "meta.json").write_text(json.dumps(meta))
    # an entry written before the sizes were recorded still counts (no regeneration of old caches)
    old = {k: v for k, v in meta.items() if k not in ("files", "packages")}
    (path / "meta.json").write_text(json.dumps(old))
    try:
        assert D._valid_cache(path)
    finally:
        (path / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("kwargs, error, match", [
    ({"num_demos": 2.0}, TypeError, "num_demos must be an int"),
    ({"num_demos": 2, "seed": "0"}, TypeError, "seed must be an int"),
    ({"num_demos": 2, "max_attempts": 1}, ValueError, "max_attempts must be >= num_demos=2"),
    ({"num_demos": 2, "obs_mode": None}, TypeError, "obs_mode must be a str"),
])
def test_bad_arguments_fail_before_planning(tmp_path, kwargs, error, match):
    with pytest.raises(error, match=match):
        D.generate_demos(ENV_ID, cache_dir=tmp_path, progress=False, **kwargs)
