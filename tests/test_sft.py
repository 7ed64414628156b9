"""SFT pipeline: chunk targets per episode, train_sft end to end on a tiny config, the checkpoint
cache, the Hydra recipe, and config errors raised before any work starts."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from _scripts import ROOT, poison_adam
from tensordict import TensorDict

import torchrl_oes.demos as demos_mod
import torchrl_oes.sft as sft
from torchrl_oes.evaluation import EvalResult
from torchrl_oes.modules import FlowMatchingActor

torch.set_num_threads(1)
# the tiny configs use a 16-step horizon on purpose (fast); train_sft warns that demos are longer
pytestmark = pytest.mark.filterwarnings("ignore:env.max_episode_steps")


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    base = tmp_path_factory.mktemp("sft")
    return {"demos": base / "demos", "cache": base / "cache", "runs": base / "runs"}


def _tiny(dirs, run: str, **sections) -> dict:
    cfg = {
        "env": {"max_episode_steps": 16},
        "demos": {"num_demos": 2, "cache_dir": str(dirs["demos"])},
        "policy": {"chunk_size": 4, "num_steps": 2,
                   "mlp": {"hidden": 32, "depth": 1, "time_embed_dim": 16}},
        "train": {"steps": 6, "batch_size": 32, "log_every": 2},
        "eval": {"every": 3, "episodes": 1, "final_episodes": 2, "final_scenes": ["fixed"],
                 "progress": False},
        "logger": {"backend": "csv", "progress": False},
        "cache": {"dir": str(dirs["cache"])},
        "run_dir": str(dirs["runs"] / run),
    }
    for name, values in sections.items():
        cfg[name] = {**cfg.get(name, {}), **values}
    return cfg


# ----------------------------------------------------------------------------- targets
def test_chunk_targets_never_cross_episodes():
    lengths = [3, 5]
    steps = torch.cat([torch.arange(n) for n in lengths])
    episode = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    action = (episode * 100 + steps).float().unsqueeze(-1).repeat(1, 2)
    flat = TensorDict(observation=torch.randn(8, 3), action=action, episode=episode, step=steps,
                      batch_size=[8])
    out = sft.chunk_targets(flat[torch.randperm(8)], 4)  # order of the steps does not matter
    assert out.batch_size == (8,)
    for i, n in enumerate(lengths):
        ep = out[out["episode"] == i]
        for t in range(n):
            chunk = ep["action_chunk"][t, :, 0]
            want = [i * 100 + min(t + k, n - 1) for k in range(4)]
            assert chunk.tolist() == want  # past the end: the last action, flagged as padding
            assert ep["action_is_pad"][t].tolist() == [t + k >= n for k in range(4)]
    with pytest.raises(ValueError, match="chunk_size"):
        sft.chunk_targets(flat, 0)


# ----------------------------------------------------------------------------- config
def test_cache_key_tracks_training_sections_only(dirs):
    a = sft.make_config(_tiny(dirs, "k"))
    b = sft.make_config(_tiny(dirs, "k", eval={"final_episodes": 7}, logger={"backend": "none"}))
    c = sft.make_config(_tiny(dirs, "k", train={"steps": 7}))
    d = sft.make_config(_tiny(dirs, "k", policy={"dit": {"width": 32}}))  # unused net's options
    assert sft.cache_key(a) == sft.cache_key(b) == sft.cache_key(d) != sft.cache_key(c)
    assert sft.cache_path(a).parent.parent == dirs["cache"]


@pytest.mark.parametrize(
    "override,match",
    [
        ({"policy": {"chunk_size": 0}}, "policy.chunk_size"),
        ({"policy": {"net": "transformer"}}, "policy.net"),
        ({"policy": {"num_steps": -1}}, "policy.num_steps"),
        ({"train": {"lr": 0.0}}, "train.lr"),
        ({"train": {"lr_schedule": "linear"}}, "train.lr_schedule"),
        ({"demos": {"num_demos": 0}}, "demos.num_demos"),
        ({"env": {"env_id": "NoSuchTask-v0"}}, "env.env_id"),
        ({"eval": {"final_scenes": ["fixed", "moon"]}}, "eval scenes"),
        ({"logger": {"backend": "paper"}}, "logger.backend"),
        ({"train": {"stepz": 3}}, "invalid SFT config"),
        ({"eval": {"seed": None}}, "eval.seed"),
        ({"eval": {"fixed_scene_seed": -1}}, "eval scenes 'fixed'"),
        ({"eval": {"final_scenes": ["pool"], "num_scenes": 0}}, "eval scenes 'pool'"),
        ({"env": {"sim_backend": "physx_cuda"}}, "the SFT step trains its policy on the CPU"),
        ({"policy": {"mlp": {"depth": 0}}}, "policy.mlp.depth must be an int >= 1"),
        ({"policy": {"mlp": {"time_embed_dim": 63}}}, "policy.mlp.time_embed_dim must be even"),
        ({"policy": {"net": "dit", "dit": {"time_embed_dim": 9}}}, "policy.dit.time_embed_dim must be even"),
        ({"policy": {"net": "dit", "dit": {"num_heads": 0}}}, "policy.dit.num_heads must be an int >= 1"),
        ({"policy": {"net": "dit", "dit": {"mlp_ratio": 0.001}}}, "policy.dit.mlp_ratio must be a finite number > 0"),
        ({"policy": {"net": "dit", "dit": {"mlp_ratio": float("inf")}}}, "policy.dit.mlp_ratio must be a finite"),
        ({"policy": {"net": "dit", "dit": {"mlp_ratio": "abc"}}}, "policy.dit.mlp_ratio must be a finite"),
        ({"train": {"lr": float("inf")}}, "train.lr must be a finite number > 0"),
        ({"env": {"obs_mode": "rgb"}}, "env.obs_mode='rgb'"),
        ({"env": {"control_mode": "pd_bogus"}}, "env.control_mode must be one of Panda's controllers"),
    ],
)
def test_bad_config_fails_before_work(dirs, monkeypatch, override, match):
    def boom(*args, **kwargs):
        raise AssertionError("demos were requested before the config was validated")

    monkeypatch.setattr(demos_mod, "generate_demos", boom)
    cfg = _tiny(dirs, "bad")
    for name, values in override.items():
        cfg[name] = {**cfg[name], **values}
    with pytest.raises(ValueError, match=match):
        sft.train_sft(cfg)
    with pytest.raises(ValueError, match=match):
        sft.load_or_train_sft(cfg)


def test_a_failing_final_evaluation_keeps_the_trained_policy(dirs, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("evaluation broke")

    monkeypatch.setattr(sft, "_evaluate", broken)
    cfg = _tiny(dirs, "evalfails", train={"steps": 5}, eval={"every": 0})
    with pytest.raises(RuntimeError, match="evaluation broke"):
        sft.train_sft(cfg)
    saved = FlowMatchingActor.load_checkpoint(dirs["runs"] / "evalfails" / "actor.pt")
    assert saved.checkpoint_extra["train_steps"] == 5 and saved.checkpoint_extra["eval"] == {}
    assert sft.cache_path(sft.make_config(cfg)).is_file()  # the next call loads it instead of training


def test_a_run_dir_holding_an_sft_run_is_refused_before_work(dirs, monkeypatch):
    cfg = _tiny(dirs, "twice", train={"steps": 3}, eval={"every": 0, "final_episodes": 0})
    sft.train_sft(cfg, overwrite=True)  # a first run (overwrite: the module's other tests may rerun)
    first = FlowMatchingActor.load_checkpoint(dirs["runs"] / "twice" / "actor.pt")
    real = demos_mod.generate_demos

    def boom(*args, **kwargs):
        raise AssertionError("demos were requested before the run_dir was checked")

    monkeypatch.setattr(demos_mod, "generate_demos", boom)
    with pytest.raises(FileExistsError, match=r"twice already holds an SFT run \(actor.pt\)"):
        sft.train_sft(cfg)
    with pytest.raises(FileExistsError, match="already holds an SFT run"):
        sft.train_sft({**cfg, "run_dir": None}, run_dir=dirs["runs"] / "twice")
    with pytest.raises(TypeError, match="overwrite must be True or False, got 'yes'"):
        sft.train_sft(cfg, overwrite="yes")
    again = FlowMatchingActor.load_checkpoint(dirs["runs"] / "twice" / "actor.pt")
    assert again.checkpoint_extra == first.checkpoint_extra  # nothing was written over
    monkeypatch.setattr(demos_mod, "generate_demos", real)
    sft.train_sft(cfg | {"train": {**cfg["train"], "steps": 4}}, overwrite=True)
    assert FlowMatchingActor.load_checkpoint(dirs["runs"] / "twice" / "actor.pt").checkpoint_extra["train_steps"] == 4


def test_non_finite_training_saves_nothing(dirs, monkeypatch):
    poison_adam(monkeypatch)  # every step blows the weights up
    cfg = _tiny(dirs, "nan", train={"steps": 5, "lr_schedule": "constant"}, eval={"every": 0})
    with pytest.raises(FloatingPointError, match="flow-matching loss is nan at step 2"):
        sft.train_sft(cfg)
    assert not (dirs["runs"] / "nan" / "actor.pt").exists()
    assert not sft.cache_path(sft.make_config(cfg)).exists()  # no NaN cache entry for later runs
    # and the last guard, at the save itself
    from torchrl_oes.modules import make_flow_actor

    actor = make_flow_actor(4, 2, 4, hidden=8, depth=1)
    with torch.no_grad():
        next(actor.parameters()).fill_(float("inf"))
    with pytest.raises(FloatingPointError, match="weights are not finite"):
        sft._atomic_save(actor, dirs["runs"] / "nan" / "x.pt", {})
    assert not (dirs["runs"] / "nan" / "x.pt").exists()


# ----------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def trained(dirs):
    cfg = _tiny(dirs, "first")
    return cfg, sft.load_or_train_sft(cfg)


def test_train_sft_end_to_end(dirs, trained):
    cfg, (actor, path, results) = trained
    assert path == dirs["runs"] / "first" / "actor.pt" and path.is_file()
    assert set(results) == {"fixed"} and isinstance(results["fixed"], EvalResult)
    assert results["fixed"].num_episodes == 2
    loaded = FlowMatchingActor.load_checkpoint(path)
    extra = loaded.checkpoint_extra
    assert (extra["env_id"], extra["control_mode"]) == ("PushCube-v1", "pd_ee_delta_pos")
    assert (extra["chunk_size"], extra["max_episode_steps"]) == (4, 16)
    assert extra["config"]["train"]["steps"] == 6 and extra["eval"]["fixed"]["num_episodes"] == 2
    assert len(extra["eval_history"]) == 1 and extra["eval_history"][0]["step"] == 3
    # a fine-tuned copy keeps the task metadata but not the SFT policy's own evaluation
    kept = sft.inherited_extra(loaded)
    assert "eval" not in kept and set(kept) == set(extra) - {"eval"}
    assert kept["env_id"] == "PushCube-v1" and kept["chunk_size"] == 4
    # weights and normalization round-trip; the actions were normalized from the demos
    torch.testing.assert_close(loaded.action_loc, actor.action_loc)
    assert not torch.equal(actor.action_scale, torch.ones_like(actor.action_scale))
    obs = TensorDict(observation=torch.randn(3, 35), batch_size=[3])
    torch.manual_seed(0)
    a = actor(obs.clone())["action"]
    torch.manual_seed(0)
    torch.testing.assert_close(loaded(obs.clone())["action"], a)
    # cached copy, and the CSV logs with the fixed metric names
    assert sft.cache_path(cfg).is_file()
    scalars = dirs["runs"] / "first" / "sft_maniskill" / "scalars"
    for name in ("loss/flow", "eval/success_once", "eval/fixed/success_once",
                 "time/train_s", "time/total_s"):
        assert (scalars / f"{name}.csv").is_file(), name


def test_second_call_hits_cache(dirs, trained, monkeypatch):
    cfg, (actor, _, results) = trained

    def boom(*args, **kwargs):
        raise AssertionError("cache miss: training ran again")

    monkeypatch.setattr(sft, "train_sft", boom)
    monkeypatch.setattr(demos_mod, "generate_demos", boom)
    # eval/logger/run_dir changes do not invalidate the cache
    again, path, res = sft.load_or_train_sft(
        _tiny(dirs, "second", eval={"final_episodes": 5}, logger={"backend": "none"})
    )
    assert path == sft.cache_path(cfg)
    assert not (dirs["runs"] / "second").exists()
    for p, q in zip(actor.state_dict().values(), again.state_dict().values()):
        assert torch.equal(p, q)
    assert res["fixed"].to_dict() == results["fixed"].to_dict()
    # the "fixed" scene its users (and the checkpoints they derive) mean is the current config's
    moved, _, _ = sft.load_or_train_sft(_tiny(dirs, "moved", eval={"fixed_scene_seed": 7}))
    assert moved.checkpoint_extra["eval_fixed_scene_seed"] == 7
    assert again.checkpoint_extra["eval_fixed_scene_seed"] == 1000
    # the same through a spawned child (the GPU sim's default): the parent reads the file
    isolated, iso_path, _ = sft.load_sft_baseline(_tiny(dirs, "moved", eval={"fixed_scene_seed": 7}), isolate=True)
    assert iso_path == sft.cache_path(cfg) and isolated.checkpoint_extra["eval_fixed_scene_seed"] == 7
    assert all(torch.equal(p, q) for p, q in zip(actor.state_dict().values(), isolated.state_dict().values()))
    # a training change is a miss
    with pytest.raises(AssertionError, match="cache miss"):
        sft.load_or_train_sft(_tiny(dirs, "third", train={"steps": 7}))


def test_hydra_recipe(dirs, trained):
    run_dir = dirs["runs"] / "hydra"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [
        sys.executable, str(ROOT / "recipes" / "sft_maniskill.py"),
        "env.max_episode_steps=16", "demos.num_demos=2", f"demos.cache_dir={dirs['demos']}",
        "policy.chunk_size=4", "policy.num_steps=2", "policy.mlp.hidden=32", "policy.mlp.depth=1",
        "train.steps=3", "train.batch_size=16", "eval.every=0", "eval.final_episodes=0",
        "logger.progress=false", f"cache.dir={dirs['cache']}", f"hydra.run.dir={run_dir}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (run_dir / "actor.pt").is_file() and (run_dir / ".hydra" / "config.yaml").is_file()
    bad = subprocess.run(cmd[:2] + ["policy.chunk_size=0", f"hydra.run.dir={run_dir}_bad"],
                         capture_output=True, text=True, env=env, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "policy.chunk_size" in bad.stderr
