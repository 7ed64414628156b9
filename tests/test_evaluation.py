"""Evaluation: Wilson intervals, evaluate_policy on ManiSkill (exact counts, per-scene, seeding),
the env-side ActionScaling (both directions), and the CLI's argument errors."""
from __future__ import annotations

import json
import math
import re
import types
from pathlib import Path

import pytest
import torch
from _scripts import load_script
from tensordict import TensorDict

from torchrl_oes.evaluation import (
    EvalResult,
    add_action_scaling,
    evaluate_policy,
    main,
    make_policy_env,
    scene_config,
    wilson_interval,
)
from torchrl_oes.modules import fit_normalization, make_flow_actor

torch.set_num_threads(1)

ENV_ID = "PushCube-v1"
CM = "pd_ee_delta_pos"
H = 4
HORIZON = 2 * H  # two chunks per episode: keeps the sim cheap


def _actor(seed: int = 0):
    torch.manual_seed(seed)
    actor = make_flow_actor(35, 4, H, hidden=16, depth=1, num_steps=2)
    # a non-trivial normalization, so that a wrong direction would show
    acts = torch.tensor([[-0.5, -0.2, 0.1, -1.0], [0.7, 0.4, 0.3, 1.0]])
    fit_normalization(actor, None, acts)
    return actor


# ----------------------------------------------------------------------------- wilson
@pytest.mark.parametrize(
    "k,n,expected",
    [(8, 10, (0.490, 0.943)), (0, 10, (0.0, 0.278)), (10, 10, (0.722, 1.0)),
     (161, 200, (0.745, 0.854)), (83, 200, (0.349, 0.484))],
)
def test_wilson_known_values(k, n, expected):
    low, high = wilson_interval(k, n)
    assert low == pytest.approx(expected[0], abs=1e-3)
    assert high == pytest.approx(expected[1], abs=1e-3)
    assert 0.0 <= low <= k / n <= high <= 1.0


def test_wilson_edges_and_errors():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == 1.0
    lo99, hi99 = wilson_interval(8, 10, z=2.576)
    lo95, hi95 = wilson_interval(8, 10)
    assert lo99 < lo95 and hi99 > hi95
    for bad in [(11, 10), (-1, 10), (1, -1)]:
        with pytest.raises(ValueError, match="successes <= n"):
            wilson_interval(*bad)


def test_eval_result_aggregation_roundtrip():
    eps = [
        {"index": i, "env_row": 0, "scene_id": i % 2, "scene_seed": 10 + i % 2,
         "success_once": i < 3, "success_at_end": i < 2, "num_chunks": 2, "return": 0.0}
        for i in range(5)
    ]
    res = EvalResult.from_episodes(eps, seed=3, label="x")
    assert (res.num_success_once, res.num_success_at_end) == (3, 2)
    assert res.success_once_ci == wilson_interval(3, 5)
    assert [(s.scene_id, s.n, s.success_once) for s in res.per_scene] == [(0, 3, 2), (1, 2, 1)]
    again = EvalResult.from_dict(res.to_dict())
    assert again.to_dict() == res.to_dict() and again.sim_device == "cpu"
    on_gpu = EvalResult.from_dict(EvalResult.from_episodes(eps, sim_device="cuda").to_dict(episodes=False))
    assert on_gpu.sim_device == "cuda"
    summary = EvalResult.from_dict(res.to_dict(episodes=False))
    assert summary.success_once == res.success_once and summary.episodes == []
    assert "success_once" in res.table() and res.metrics()["eval/success_once"] == 0.6


# ----------------------------------------------------------------------------- ActionScaling
def test_clip_actions_clips_the_normalized_chunk_before_scaling():
    actor = _actor()
    big = torch.full((1, H, 4), 3.0)
    big[..., 0] = -3.0
    env = make_policy_env(actor, ENV_ID, scenes="fixed", control_mode=CM, max_episode_steps=HORIZON,
                          clip_actions=(-1.0, 1.0))
    plain = make_policy_env(actor, ENV_ID, scenes="fixed", control_mode=CM, max_episode_steps=HORIZON)
    try:
        assert type(env.transform[-1]).__name__ == "ClipTransform"
        # the inverse path, outermost first: clip in normalized units, then scale to env units
        td = TensorDict(action=big.clone(), batch_size=[1])
        for t in (env.transform[-1], env.transform[-2]):  # clip, then ActionScaling
            td = t.inv(td)
        torch.testing.assert_close(td["action"], actor.unnormalize_action(big.clamp(-1.0, 1.0)))
        td = TensorDict(action=big.clone(), batch_size=[1])
        td = plain.transform[-1].inv(td)  # ActionScaling only
        torch.testing.assert_close(td["action"], actor.unnormalize_action(big))  # not clipped
        with torch.no_grad():
            assert env.rollout(2, actor).shape[-1] == 2  # and it runs
    finally:
        env.close()
        plain.close()
    with pytest.raises(ValueError, match="low < high"):
        make_policy_env(actor, ENV_ID, scenes="fixed", control_mode=CM, clip_actions=(1.0, -1.0))


def test_action_scaling_round_trip_and_spec():
    actor = _actor()
    env = make_policy_env(actor, ENV_ID, scenes="fixed", control_mode=CM,
                          max_episode_steps=HORIZON)
    try:
        scaling = env.transform[-1]
        assert type(scaling).__name__ == "ActionScaling"
        # the transform holds the actor's buffers (no copy): a refit is seen by the env
        assert scaling.loc.data_ptr() == actor.action_loc.data_ptr()
        norm = torch.rand(1, H, 4) * 2 - 1
        td = TensorDict(action=norm.clone(), batch_size=[1])
        env_units = scaling.inv(td.clone())["action"]
        torch.testing.assert_close(env_units, actor.unnormalize_action(norm))
        torch.testing.assert_close(env_units, norm * actor.action_scale + actor.action_loc)
        back = scaling(TensorDict(action=env_units, batch_size=[1]))["action"]
        torch.testing.assert_close(back, norm)
        torch.testing.assert_close(actor.normalize_action(env_units), norm)
        # advertised (normalized) bounds are the env's [-1, 1] mapped forward
        low = env.action_spec.space.low
        torch.testing.assert_close(low[0, 0], (-1 - actor.action_loc) / actor.action_scale)
    finally:
        env.close()


def test_action_scaling_executes_env_units():
    """The scaled env executes a normalized chunk exactly as the raw env executes it unnormalized."""
    from torchrl_oes.envs import make_maniskill_env

    actor = _actor()
    kw = dict(sim_backend="cpu", control_mode=CM, chunk_size=H, max_episode_steps=HORIZON,
              scenes=3, ignore_terminations=True)
    raw = make_maniskill_env(ENV_ID, **kw)
    scaled = add_action_scaling(make_maniskill_env(ENV_ID, **kw), actor)
    try:
        norm = torch.rand(1, H, 4) * 2 - 1
        td_s = scaled.reset()
        td_s["action"] = norm.clone()
        out_s = scaled.step(td_s)
        td_r = raw.reset()
        td_r["action"] = actor.unnormalize_action(norm)
        out_r = raw.step(td_r)
        torch.testing.assert_close(out_s["next", "observation"], out_r["next", "observation"])
        assert torch.equal(out_s["action"], norm)  # the root keeps the policy's (normalized) chunk
        # and not the same as executing the normalized chunk as if it were env units
        td_r = raw.reset()
        td_r["action"] = norm.clone()
        out_wrong = raw.step(td_r)
        assert not torch.allclose(out_wrong["next", "observation"], out_r["next", "observation"])
    finally:
        raw.close()
        scaled.close()


def test_add_action_scaling_checks_shapes():
    from torchrl_oes.envs import make_maniskill_env

    env = make_maniskill_env(ENV_ID, sim_backend="cpu", control_mode=CM, chunk_size=H + 1,
                             max_episode_steps=HORIZON)
    try:
        with pytest.raises(ValueError, match="chunk_size=4"):
            add_action_scaling(env, _actor())
        with pytest.raises(TypeError, match="action_loc"):
            add_action_scaling(env, torch.nn.Linear(2, 2))
    finally:
        env.close()


# ----------------------------------------------------------------------------- evaluate_policy
@pytest.fixture(scope="module")
def pool_env():
    actor = _actor()
    env = make_policy_env(actor, ENV_ID, num_envs=2, parallel=False, control_mode=CM,
                          scenes={"mode": "pool", "seed": 0, "num_scenes": 3},
                          max_episode_steps=HORIZON)
    yield actor, env
    env.close(raise_if_closed=False)  # a bad-input test may have closed it already


def test_evaluate_counts_exactly_and_per_scene_sums(pool_env):
    actor, env = pool_env
    res = evaluate_policy(actor, env, num_episodes=5, seed=0, progress=False)
    assert res.num_episodes == 5 and len(res.episodes) == 5 and res.sim_device == "cpu"
    assert [e["index"] for e in res.episodes] == list(range(5))
    assert sum(s.n for s in res.per_scene) == 5
    assert sum(s.success_once for s in res.per_scene) == res.num_success_once
    assert sum(s.success_at_end for s in res.per_scene) == res.num_success_at_end
    assert {s.scene_seed for s in res.per_scene} <= {0, 1, 2}
    assert all(e["num_chunks"] == HORIZON // H for e in res.episodes)
    assert {e["env_row"] for e in res.episodes} == {0, 1}
    assert res.num_envs == 2 and res.num_chunk_steps == 2 * 3 * (HORIZON // H)
    # success_once is at least success_at_end, episode by episode
    assert all(e["success_once"] or not e["success_at_end"] for e in res.episodes)


def test_evaluate_same_seed_same_result(pool_env):
    actor, env = pool_env
    a = evaluate_policy(actor, env, num_episodes=3, seed=1, progress=False)
    b = evaluate_policy(actor, env, num_episodes=3, seed=1, progress=False)
    assert a.episodes == b.episodes
    rng = torch.get_rng_state()
    evaluate_policy(actor, env, num_episodes=1, seed=2, progress=False)
    assert torch.equal(rng, torch.get_rng_state())  # the caller's RNG is untouched


def test_two_unseeded_evaluations_draw_different_latents():
    # seed=None: the latents come from the caller's RNG and advance it (a fork restored it, so two
    # unseeded evaluations in a row replayed the same episodes)
    from torchrl_oes.testing import ToyChunkEnv, ToyChunkPolicy

    env = ToyChunkEnv(batch_size=[3], chunk_size=4, action_dim=2, max_chunks=6, init_noise=0.0)
    policy = ToyChunkPolicy(2, 4, 2, noise_scale=3.0)
    torch.manual_seed(5)
    a, b = (evaluate_policy(policy, env, num_episodes=20, seed=None, progress=False) for _ in range(2))
    assert [e["return"] for e in a.episodes] != [e["return"] for e in b.episodes]
    c, d = (evaluate_policy(policy, env, num_episodes=20, seed=3, progress=False) for _ in range(2))
    assert [e["return"] for e in c.episodes] == [e["return"] for e in d.episodes]


def test_evaluate_parallel_env_matches_serial():
    """ParallelEnv workers (separate processes) count the same episodes as a SerialEnv."""
    actor = _actor()
    kw = dict(num_envs=2, control_mode=CM, max_episode_steps=HORIZON, seed=0, progress=False,
              scenes={"mode": "pool", "seed": 0, "num_scenes": 3}, num_episodes=3)
    serial = evaluate_policy(actor, ENV_ID, parallel=False, **kw)
    parallel = evaluate_policy(actor, ENV_ID, parallel=True, **kw)
    assert parallel.num_episodes == 3
    assert parallel.episodes == serial.episodes


def test_evaluate_deterministic_exploration_repeats_on_fixed_scene():
    actor = _actor()
    res = evaluate_policy(actor, ENV_ID, num_episodes=2, scenes="fixed", seed=0,
                          exploration_type="deterministic", progress=False,
                          control_mode=CM, max_episode_steps=HORIZON)
    r0, r1 = (e["return"] for e in res.episodes)
    assert r0 == r1 and res.exploration_type == "deterministic"
    assert res.per_scene[0].scene_seed == 0 and res.per_scene[0].n == 2


def test_evaluate_bad_inputs(pool_env):
    actor, env = pool_env
    with pytest.raises(ValueError, match="num_episodes"):
        evaluate_policy(actor, env, num_episodes=0)
    with pytest.raises(ValueError, match="env instance"):
        evaluate_policy(actor, env, num_episodes=1, scenes="fixed")
    with pytest.raises(ValueError, match="exploration_type"):
        evaluate_policy(actor, env, num_episodes=1, exploration_type="greedy")
    with pytest.raises(TypeError, match="env_or_factory"):
        evaluate_policy(actor, 3, num_episodes=1)
    with pytest.raises(ValueError, match="scenes must be"):
        scene_config("everywhere")


# ----------------------------------------------------------------------------- CLI
def test_cli_missing_checkpoint(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--checkpoint", str(tmp_path / "nope.pt")])
    assert exc.value.code == 2
    assert "no such file" in capsys.readouterr().err


def test_cli_not_a_checkpoint_and_bad_args(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    torch.save({"hello": 1}, bad)
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(bad)])
    assert "cannot load" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(bad), "--scenes", "nowhere"])
    assert "invalid choice" in capsys.readouterr().err
    ckpt = tmp_path / "noextra.pt"
    _actor().save_checkpoint(ckpt)
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(ckpt), "--episodes", "1"])
    assert "--env-id" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(ckpt), "--episodes", "0"])
    assert "--episodes" in capsys.readouterr().err


def test_cli_runs_on_checkpoint(tmp_path, capsys):
    ckpt = tmp_path / "actor.pt"
    _actor().save_checkpoint(ckpt, extra={
        "env_id": ENV_ID, "control_mode": CM, "chunk_size": H, "max_episode_steps": HORIZON,
    })
    out = tmp_path / "res.json"
    assert main(["--checkpoint", str(ckpt), "--episodes", "2", "--scenes", "fixed",
                 "--no-progress", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["num_episodes"] == 2 and not math.isnan(data["success_once"])
    assert data["clip_actions"] is True  # the default: executed as the Online-ES rollout env does
    assert "success_at_end" in capsys.readouterr().out
    assert main(["--checkpoint", str(ckpt), "--episodes", "1", "--scenes", "fixed", "--no-clip-actions",
                 "--no-progress", "--json", str(out), "--frames", str(tmp_path / "f.png"), "--num-frames", "2"]) == 0
    data = json.loads(out.read_text())
    assert data["clip_actions"] is False
    assert (tmp_path / "f.png").is_file() and "(2 of 3 frames)" in capsys.readouterr().out
    # what it was computed with: the checkpoint's weights and the software stack
    from importlib.metadata import version

    from torchrl_oes.modules import FlowMatchingActor
    from torchrl_oes.sft import weights_fingerprint

    assert data["checkpoint_fingerprint"] == weights_fingerprint(FlowMatchingActor.load_checkpoint(ckpt).state_dict())
    assert data["provenance"]["packages"]["torch"] == version("torch")
    assert data["provenance"]["packages"]["mani_skill"] == version("mani_skill")


def test_cli_evaluates_a_gpu_sim_checkpoint_on_the_cpu_sim_when_told(tmp_path, capsys):
    ckpt = tmp_path / "gpu_actor.pt"
    _actor().save_checkpoint(ckpt, extra={"env_id": ENV_ID, "control_mode": CM, "chunk_size": H,
                                          "max_episode_steps": HORIZON, "sim_backend": "physx_cuda"})
    if not torch.cuda.is_available():  # as trained: the GPU sim, which this machine lacks
        with pytest.raises(SystemExit):
            main(["--checkpoint", str(ckpt), "--episodes", "1", "--scenes", "fixed", "--no-progress"])
        assert "physx_cuda" in capsys.readouterr().err
    out = tmp_path / "res.json"
    assert main(["--checkpoint", str(ckpt), "--episodes", "1", "--scenes", "fixed", "--no-progress",
                 "--sim-backend", "cpu", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["num_episodes"] == 1


def test_provenance_differences_name_what_changed():
    from torchrl_oes.provenance import provenance, provenance_differences

    here = provenance()
    assert provenance_differences(here, provenance()) == []
    other = {**here, "cpu": "another cpu", "packages": {**here["packages"], "numpy": "0.0.1"}}
    assert provenance_differences(here, other) == [f"cpu {here['cpu']} vs another cpu",
                                                   f"numpy {here['packages']['numpy']} vs 0.0.1"]
    assert provenance_differences(None, here) == ["no provenance recorded"]


def test_provenance_records_the_kernels_torch_dispatches_to():
    # same packages, other vector ISA: the SFT weights differ (docs/reproducibility.md)
    import torch

    from torchrl_oes.provenance import provenance, provenance_differences

    here = provenance()
    assert here["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert here["torch_threads"] == torch.get_num_threads()
    other = {**here, "cpu_capability": "DEFAULT", "torch_threads": here["torch_threads"] + 1}
    assert provenance_differences(here, other) == [f"cpu_capability {here['cpu_capability']} vs DEFAULT",
                                                   f"torch_threads {here['torch_threads']} vs {here['torch_threads'] + 1}"]
    older = {k: v for k, v in here.items() if k not in ("cpu_capability", "torch_threads")}
    assert provenance_differences(older, here) == []  # not recorded is not a difference


def test_per_scene_comparison_joins_evaluations_by_scene(tmp_path, monkeypatch):
    from torchrl_oes.evaluation import per_scene_comparison, plot_per_scene

    def res(scenes):
        per = [{"scene_id": i, "scene_seed": 100 + i, "n": n, "success_once": k, "success_at_end": k}
               for i, (n, k) in scenes.items()]
        total_n = sum(n for n, _ in scenes.values())
        return {"per_scene": per, "success_once": sum(k for _, k in scenes.values()) / total_n}

    rows = per_scene_comparison({"baseline": res({0: (4, 1), 2: (2, 2)}),
                                 "adapted": res({0: (4, 3), 1: (1, 0)})})
    assert [(r["scene_id"], r["scene_seed"]) for r in rows] == [(0, 100), (1, 101), (2, 102)]
    assert rows[0]["baseline_rate"] == 0.25 and rows[0]["adapted_rate"] == 0.75
    assert rows[1]["baseline_n"] == 0 and math.isnan(rows[1]["baseline_rate"])
    assert rows[2]["adapted_n"] == 0 and rows[2]["baseline_rate"] == 1.0
    path = plot_per_scene({"baseline": res({0: (4, 1)}), "adapted": res({0: (4, 3)})},
                          tmp_path / "s.png", "t")
    assert Path(path).stat().st_size > 0

    # the legend names the bars as asked (a control run's "adapted" policy is not the method)
    import matplotlib.pyplot as plt
    closed = []
    monkeypatch.setattr(plt, "close", closed.append)
    plot_per_scene({"baseline": res({0: (4, 1)}), "adapted": res({0: (4, 3)})}, tmp_path / "c.png", "t",
                   labels={"adapted": "outcome-blind control"})
    legend = [t.get_text() for t in closed[0].axes[0].get_legend().get_texts()]
    assert legend == ["baseline (0.250 overall)", "outcome-blind control (0.750 overall)"]
    # key="success_at_end" draws that rate (bar heights and legend), and a bad key is one error
    at_end = {**res({0: (4, 1)}), "success_at_end": 0.0}
    at_end["per_scene"] = [{**s, "success_at_end": 0} for s in at_end["per_scene"]]
    plot_per_scene({"a": at_end}, tmp_path / "e.png", "t", key="success_at_end")
    ax = closed[1].axes[0]
    assert [b.get_height() for b in ax.patches] == [0.0] and ax.get_ylabel() == "success_at_end per scene"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["a (0.000 overall)"]
    with pytest.raises(ValueError, match="key must be 'success_once' or 'success_at_end'"):
        plot_per_scene({"a": at_end}, tmp_path / "f.png", "t", key="return")
    with pytest.raises(ValueError, match="key must be 'success_once' or 'success_at_end'"):
        per_scene_comparison({"a": at_end}, key="return")
    assert not (tmp_path / "f.png").exists()


def test_success_curve_leaves_out_a_series_that_was_not_evaluated(tmp_path, monkeypatch):
    """eval.baseline=false (e.g. a control run): no SFT line, and no legend entry for it."""
    import matplotlib.pyplot as plt

    from torchrl_oes.evaluation import plot_success_curve

    def point(update, rate):
        return {"success_once": rate, "success_once_ci": [rate - 0.1, rate + 0.1]}

    closed = []
    monkeypatch.setattr(plt, "close", closed.append)
    both = [{"update": u, "adapted": point(u, 0.5 + 0.1 * u), "baseline": point(u, 0.5)} for u in (0, 2)]
    plot_success_curve(both, tmp_path / "a.png", "t", "Online-ES")
    adapted_only = [{"update": u, "adapted": point(u, 0.6)} for u in (0, 2)]
    plot_success_curve(adapted_only, tmp_path / "b.png", "t", "outcome-blind control")
    labels = [[t.get_text() for t in fig.axes[0].get_legend().get_texts()] for fig in closed]
    assert labels == [["Online-ES", "SFT baseline (no updates)"], ["outcome-blind control"]]
    assert [len(fig.axes[0].lines) for fig in closed] == [2, 1]
    assert (tmp_path / "b.png").stat().st_size > 0


def test_paired_comparison_is_an_exact_mcnemar_test_over_the_same_episodes(tmp_path, capsys, monkeypatch):
    from torchrl_oes.evaluation import paired_comparison

    def ev(outcomes):  # what the CLI's --json holds: EvalResult.to_dict() with its episodes
        episodes = [{"index": i, "env_row": 0, "scene_id": i % 2, "scene_seed": 1000 + i % 2,
                     "success_once": bool(o), "success_at_end": bool(o), "num_chunks": 1,
                     "return": 0.0} for i, o in enumerate(outcomes)]
        return EvalResult.from_episodes(episodes).to_dict()

    # 20 episodes: 8 solved by a alone, 2 by b alone, 5 by both, 5 by neither
    a = [1] * 8 + [0] * 2 + [1] * 5 + [0] * 5
    b = [0] * 8 + [1] * 2 + [1] * 5 + [0] * 5
    c = paired_comparison(ev(a), ev(b))
    assert (c["n"], c["only_a"], c["only_b"]) == (20, 8, 2)
    assert c["rate_a"] == 13 / 20 and c["rate_b"] == 7 / 20
    assert c["p_value"] == pytest.approx(2 * (1 + 10 + 45) / 2**10)  # two-sided binomial, n = 10
    assert c["scenes_up"] + c["scenes_down"] + c["scenes_equal"] == 2
    assert paired_comparison(ev(a), ev(a))["p_value"] == 1.0
    with pytest.raises(ValueError, match="did not run the same episodes"):
        paired_comparison(ev(a), ev(b[:-1]))
    with pytest.raises(ValueError, match="no per-episode records"):
        paired_comparison({"episodes": []}, ev(b))
    # a scene seed is another scene on ManiSkill's GPU sim: a CPU and a GPU evaluation do not pair
    on_gpu = ev(b) | {"sim_device": "cuda"}
    with pytest.raises(ValueError, match="a ran on the cpu sim, b on the cuda sim"):
        paired_comparison(ev(a), on_gpu)
    old = {k: v for k, v in ev(a).items() if k != "sim_device"}  # a file written before the field
    assert paired_comparison(old, ev(b))["only_a"] == 8

    # the benchmark's table: a split too wide for float64 reads "<1e-300", never a p of 0
    tool = load_script("benchmarks/paired_compare.py")
    for name, outcomes in (("wide_a", [1] * 1100), ("wide_b", [0] * 1100), ("a", a), ("b", b)):
        (tmp_path / f"{name}.json").write_text(json.dumps(ev(outcomes)))
    assert paired_comparison(ev([1] * 1100), ev([0] * 1100))["p_value"] < 1e-300
    tool.main([f"a={tmp_path / 'wide_a.json'}", f"b={tmp_path / 'wide_b.json'}"])
    row = capsys.readouterr().out.splitlines()[-1].split()
    assert row[:6] == ["a", "vs", "b", "1100", "0", "<1e-300"]
    tool.main([f"a={tmp_path / 'a.json'}", f"b={tmp_path / 'b.json'}"])
    out = capsys.readouterr().out
    assert out.splitlines()[-1].split()[3:6] == ["8", "2", "0.11"]
    assert "note: no provenance recorded for a, b" in out
    # evaluations made on different recorded stacks: said, and the table still printed
    from torchrl_oes.provenance import provenance

    here = provenance()
    for name, cpu in (("pa", here["cpu"]), ("pb", "another cpu")):
        (tmp_path / f"{name}.json").write_text(json.dumps({**ev(a if name == "pa" else b),
                                                            "provenance": {**here, "cpu": cpu}}))
    tool.main([f"a={tmp_path / 'pa.json'}", f"b={tmp_path / 'pb.json'}"])
    out = capsys.readouterr().out
    assert f"note: a and b were evaluated on different stacks (cpu {here['cpu']} vs another cpu)" in out
    assert "no provenance recorded" not in out and out.splitlines()[-1].split()[3:6] == ["8", "2", "0.11"]
    # --per-scene-plot: each scene's rate per policy, recounted from the episodes (not the stored summary)
    import matplotlib.pyplot as plt
    figures = []
    monkeypatch.setattr(plt, "close", figures.append)
    stale = {**ev(a), "per_scene": []}
    (tmp_path / "stale.json").write_text(json.dumps(stale))
    tool.main([f"a={tmp_path / 'stale.json'}", f"b={tmp_path / 'b.json'}", "--per-scene-plot", str(tmp_path / "s.png")])
    assert f"wrote {tmp_path / 's.png'}" in capsys.readouterr().out and (tmp_path / "s.png").stat().st_size > 0
    heights = [round(p.get_height(), 3) for p in figures[-1].axes[0].patches]
    # scene 0 holds the even episodes, scene 1 the odd ones: a solves 7 / 10 and 6 / 10, b 4 / 10 and 3 / 10
    assert heights == [0.7, 0.6, 0.4, 0.3]
    # the table's scene counts come from the episodes too: the stale summary above changes nothing
    tool.main([f"a={tmp_path / 'stale.json'}", f"b={tmp_path / 'b.json'}"])
    assert capsys.readouterr().out.splitlines()[-1].split()[-5:] == ["2", "/", "0", "/", "0"]
    # a missing or unreadable file, a JSON of another kind, a name given twice, runs of other episodes:
    # one error naming it, before any table is printed
    (tmp_path / "bad.json").write_text("{")
    (tmp_path / "summary.json").write_text(json.dumps({"updates": 4, "final": {}}))
    (tmp_path / "short.json").write_text(json.dumps(ev(b[:-1])))
    for arg, match in ((f"c={tmp_path / 'missing.json'}", "c: no evaluation JSON at"),
                       (f"c={tmp_path / 'bad.json'}", "c: .*bad.json is not an evaluation JSON"),
                       (f"c={tmp_path / 'summary.json'}", "c: not an evaluation JSON with episodes"),
                       (f"a={tmp_path / 'b.json'}", "the name 'a' is given twice"),
                       (f"c={tmp_path / 'short.json'}", "a vs c: paired_comparison: the two evaluations did not")):
        with pytest.raises(SystemExit):
            tool.main([f"a={tmp_path / 'a.json'}", arg])
        captured = capsys.readouterr()
        assert captured.out == "" and re.search(match, captured.err)


def test_recorded_frames_are_the_evaluations_first_episode(tmp_path):
    # the episode in the picture is the one evaluate_policy counts first (one env, same seed)
    from torchrl_oes.evaluation import record_episode_frames

    actor = _actor()
    chunks = []

    def spy(td):
        out = actor(td)
        chunks.append(out["action"].reshape(H, -1).clone())
        return out

    kwargs = dict(scenes="fixed", control_mode=CM, max_episode_steps=HORIZON)
    env = make_policy_env(actor, ENV_ID, **kwargs)
    res = evaluate_policy(spy, env, num_episodes=1, seed=3, progress=False)
    env.close()
    kwargs["seed"] = 3
    record = record_episode_frames(actor, ENV_ID, tmp_path / "frames.png", num_frames=3, **kwargs)
    assert len(record["actions"]) == res.episodes[0]["num_chunks"] == HORIZON // H
    for mine, theirs in zip(record["actions"], chunks):
        torch.testing.assert_close(mine, theirs, rtol=0, atol=0)
    assert record["success_once"] == res.episodes[0]["success_once"]
    frames = record["frames"]
    assert frames.dtype == torch.uint8 and frames.shape == (HORIZON // H + 1, 128, 128, 3)
    assert (frames[-1].float() - frames[0].float()).abs().mean() > 0.5  # the arm moved
    assert record["shown"] == [0, 1, 2]
    import matplotlib.image

    picture = matplotlib.image.imread(record["path"])
    assert picture.shape[1] > picture.shape[0] > 100  # a row of frames
    with pytest.raises(ValueError, match="num_frames"):
        record_episode_frames(actor, ENV_ID, num_frames=0, **kwargs)
    # more frames asked for than the episode has: every frame, the last one included
    assert record_episode_frames(actor, ENV_ID, num_frames=8, **kwargs)["shown"] == [0, 1, 2]


def test_long_episodes_are_counted_and_an_endless_one_raises():
    # 150 one-step chunks per episode: past the old total limit of 100 policy calls per episode
    from torchrl_oes.testing import ToyChunkEnv, ToyChunkPolicy

    env = ToyChunkEnv(batch_size=[1], chunk_size=1, max_chunks=150)
    policy = ToyChunkPolicy(env.observation_spec["observation"].shape[-1], 1, env.action_spec.shape[-1])
    res = evaluate_policy(policy, env, num_episodes=3, progress=False, success_once_key="none",
                          success_at_end_key="none")
    assert [e["num_chunks"] for e in res.episodes] == [150, 150, 150]  # the toy policy never succeeds
    with pytest.raises(RuntimeError, match="without ending"):
        evaluate_policy(policy, env, num_episodes=1, progress=False, max_episode_chunks=20)


def test_cli_pool_default_is_the_pool_the_checkpoint_was_adapted_on(tmp_path):
    ckpt = tmp_path / "actor.pt"
    _actor().save_checkpoint(ckpt, extra={
        "env_id": ENV_ID, "control_mode": CM, "chunk_size": H, "max_episode_steps": HORIZON,
        "train_scenes": {"mode": "pool", "seed": 1000, "num_scenes": 2, "order": "random"},
    })
    out = tmp_path / "res.json"
    # its first seed and size (cycled: every scene as often, whatever the training order)
    assert main(["--checkpoint", str(ckpt), "--episodes", "3", "--scenes", "pool", "--no-progress",
                 "--json", str(out)]) == 0
    assert [e["scene_seed"] for e in json.loads(out.read_text())["episodes"]] == [1000, 1001, 1000]
    assert main(["--checkpoint", str(ckpt), "--episodes", "3", "--scenes", "pool", "--no-progress",
                 "--num-scenes", "3", "--json", str(out)]) == 0
    assert [e["scene_seed"] for e in json.loads(out.read_text())["episodes"]] == [1000, 1001, 1002]


def test_cli_refuses_zero_scenes_and_a_zero_horizon(tmp_path, capsys):
    ckpt = tmp_path / "actor.pt"
    _actor().save_checkpoint(ckpt, extra={"env_id": ENV_ID, "control_mode": CM, "chunk_size": H,
                                          "max_episode_steps": HORIZON})
    for flag, message in (("--num-scenes", "--num-scenes must be >= 1"),
                          ("--max-episode-steps", "--max-episode-steps must be >= 1")):
        with pytest.raises(SystemExit):
            main(["--checkpoint", str(ckpt), "--episodes", "1", "--scenes", "pool", "--no-progress", flag, "0"])
        assert message in capsys.readouterr().err


def test_cli_refuses_an_output_folder_that_does_not_exist_before_evaluating(tmp_path, capsys):
    ckpt = tmp_path / "actor.pt"
    _actor().save_checkpoint(ckpt, extra={"env_id": ENV_ID, "control_mode": CM, "chunk_size": H,
                                          "max_episode_steps": HORIZON})
    for flag in ("--json", "--frames"):
        with pytest.raises(SystemExit):
            main(["--checkpoint", str(ckpt), "--episodes", "1", "--no-progress", flag, str(tmp_path / "no" / "x")])
        assert "does not exist" in capsys.readouterr().err


def _cli_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


@pytest.fixture
def cli_checkpoint(tmp_path, monkeypatch):
    """A checkpoint the CLI accepts; building the evaluation env would fail the test."""
    from torchrl_oes import evaluation

    ckpt = tmp_path / "actor.pt"
    _actor().save_checkpoint(ckpt, extra={"env_id": ENV_ID, "control_mode": CM, "chunk_size": H,
                                          "max_episode_steps": HORIZON})

    def no_evaluation(*args, **kwargs):
        raise AssertionError("the CLI got as far as the evaluation")

    monkeypatch.setattr(evaluation, "evaluate_policy", no_evaluation)
    return ckpt


@pytest.mark.parametrize("args,message", [
    (["--seed", "-1"], "--seed must be >= 0"),
    (["--seed", str(2**64)], "--seed must be >= 0 and <= 2**64 - 1"),
    (["--scene-seed", "-5", "--scenes", "fixed"], "--scene-seed must be >= 0"),
    (["--scene-seed", str(2**31), "--scenes", "pool"], "--scene-seed must be >= 0 and <= 2**31 - 1"),
    (["--scene-seed", str(2**31 - 10), "--scenes", "pool", "--num-scenes", "20"], "scene seed 2147483638 with 20 scenes (from --scene-seed / --num-scenes)"),
    (["--env-id", "NoSuchTask-v1"], "--env-id: Unknown ManiSkill env id 'NoSuchTask-v1'"),
    (["--sim-backend", "warp"], "--sim-backend: sim_backend must be"),
])
def test_cli_refuses_bad_seeds_env_ids_and_sims_before_building_an_env(cli_checkpoint, capsys, args, message):
    err = _cli_error(["--checkpoint", str(cli_checkpoint), "--episodes", "1", "--no-progress", *args], capsys)
    assert message in err and "Traceback" not in err


def test_cli_refuses_a_folder_as_checkpoint(tmp_path, capsys):
    assert f"--checkpoint: {tmp_path} is a folder" in _cli_error(["--checkpoint", str(tmp_path)], capsys)


@pytest.mark.parametrize("content", ["text", "plain_dict", "other_format", "no_config", "a_tensor"])
def test_cli_names_a_file_that_is_not_a_checkpoint(tmp_path, capsys, content):
    path = tmp_path / f"{content}.pt"
    if content == "text":
        path.write_text("hello\n")  # torch.load's own error is "101", a pickle detail
    else:
        torch.save({"plain_dict": {"hello": 1}, "other_format": {"format": "somebody.else/v3"},
                    "no_config": {"format": "torchrl_oes.FlowMatchingActor/v1"},
                    "a_tensor": torch.zeros(3)}[content], path)
    err = _cli_error(["--checkpoint", str(path)], capsys)
    assert f"--checkpoint: cannot load {path}: not a FlowMatchingActor checkpoint saved by " \
           "FlowMatchingActor.save_checkpoint (" in err
    assert "101" not in err and "KeyError" not in err


def test_cli_names_the_control_mode_flag_and_the_supported_modes(tmp_path, capsys):
    ckpt = tmp_path / "actor.pt"
    _actor().save_checkpoint(ckpt, extra={"env_id": ENV_ID, "control_mode": "bogus", "chunk_size": H,
                                          "max_episode_steps": HORIZON})
    argv = ["--checkpoint", str(ckpt), "--episodes", "1", "--scenes", "fixed", "--no-progress"]
    err = _cli_error([*argv, "--control-mode", "pd_nonsense"], capsys)  # ManiSkill asserts it in gym.make
    assert "--control-mode: 'pd_nonsense' is not a control mode of PushCube-v1's robot" in err
    assert f"'{CM}'" in err.split("supported modes:")[1]
    err = _cli_error(argv, capsys)  # the checkpoint's own control mode
    assert f"{ckpt} (its control_mode): 'bogus' is not a control mode" in err


def test_make_policy_env_closes_what_it_built_when_scaling_fails(monkeypatch):
    import torchrl_oes.envs as envs

    from torchrl_oes import evaluation

    built = []
    make = envs.make_maniskill_env

    def recording(*args, **kwargs):
        built.append(make(*args, **kwargs))
        return built[-1]

    monkeypatch.setattr(envs, "make_maniskill_env", recording)  # make_policy_env imports it per call
    wrong = make_flow_actor(35, 3, H, hidden=16, depth=1, num_steps=2)  # 3 actions, PushCube takes 4
    with pytest.raises(ValueError):
        evaluation.make_policy_env(wrong, ENV_ID, scenes="fixed", control_mode=CM, max_episode_steps=HORIZON)
    assert len(built) == 1 and built[0].is_closed, "the env built before the failure was left open"


def test_the_device_check_takes_cuda_as_the_current_cuda_device(monkeypatch):
    """A policy moved with .to("cuda") reports cuda:0, the GPU sim's device is "cuda": the same device."""
    import torchrl_oes.envs as envs
    import torchrl_oes.envs.maniskill as maniskill

    from torchrl_oes import evaluation

    class Built(Exception):
        pass

    def built(*args, **kwargs):
        raise Built

    class OnCuda0(torch.nn.Module):  # reports cuda:0 without a GPU
        chunk_size = H

        def parameters(self, recurse=True):
            return iter([types.SimpleNamespace(device=torch.device("cuda", 0))])

        def buffers(self, recurse=True):
            return iter([])

    monkeypatch.setattr(envs, "make_maniskill_env", built)
    monkeypatch.setattr(maniskill, "_sim_device", lambda backend: torch.device("cuda"))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    with pytest.raises(Built):  # passed the check, on to building the env
        evaluation.make_policy_env(OnCuda0(), ENV_ID, sim_backend="physx_cuda", control_mode=CM)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 1)  # "cuda" is another GPU now
    with pytest.raises(ValueError, match="the policy is on cuda:0"):
        evaluation.make_policy_env(OnCuda0(), ENV_ID, sim_backend="physx_cuda", control_mode=CM)


def test_a_policy_on_another_device_than_the_sim_is_refused_before_any_env(monkeypatch):
    import torchrl_oes.envs as envs

    from torchrl_oes import evaluation

    def no_env(*args, **kwargs):
        raise AssertionError("an env was built before the device check")

    monkeypatch.setattr(envs, "make_maniskill_env", no_env)
    elsewhere = make_flow_actor(35, 4, H, hidden=16, depth=1, num_steps=2).to("meta")  # not the CPU sim's device
    with pytest.raises(ValueError, match=r"the policy is on meta but sim_backend='cpu' steps on cpu"):
        evaluation.make_policy_env(elsewhere, ENV_ID, scenes="fixed", control_mode=CM, max_episode_steps=HORIZON)
    with pytest.raises(ValueError, match="the policy is on meta"):
        evaluation.evaluate_policy(elsewhere, ENV_ID, num_episodes=1, scenes="fixed", control_mode=CM,
                                   max_episode_steps=HORIZON, progress=False)


def test_result_files_are_read_plain_gzipped_or_through_their_plain_name(tmp_path, capsys):
    import gzip

    from torchrl_oes.evaluation import load_result_json

    data = {"success_once": 0.5, "episodes": [{"index": 0}]}
    (tmp_path / "a.json").write_text(json.dumps(data))
    (tmp_path / "b.json.gz").write_bytes(gzip.compress(json.dumps(data).encode()))
    assert load_result_json(tmp_path / "a.json") == data
    assert load_result_json(tmp_path / "b.json.gz") == data
    assert load_result_json(str(tmp_path / "b.json")) == data  # the name the command wrote
    with pytest.raises(FileNotFoundError, match=r"c\.json \(nor .*c\.json\.gz\)"):
        load_result_json(tmp_path / "c.json")
    # the paired comparison reads them so too (docs/results keeps its large files gzipped)
    episodes = [{"index": i, "env_row": 0, "scene_id": 0, "scene_seed": 0, "success_once": i < 3,
                 "success_at_end": i < 3, "num_chunks": 1, "return": 0.0} for i in range(4)]
    ev = EvalResult.from_episodes(episodes).to_dict()
    (tmp_path / "x.json.gz").write_bytes(gzip.compress(json.dumps(ev).encode()))
    (tmp_path / "y.json").write_text(json.dumps(ev))
    load_script("benchmarks/paired_compare.py").main([f"x={tmp_path / 'x.json'}", f"y={tmp_path / 'y.json'}"])
    assert capsys.readouterr().out.splitlines()[-1].split()[:5] == ["x", "vs", "y", "0", "0"]
