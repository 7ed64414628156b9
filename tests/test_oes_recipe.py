"""The Online-ES main recipe end to end on a tiny config, and its config validation."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from _scripts import CONFIG_DIR, ROOT, fake_clock, load_script, poison_adam, recipe_cfg, record_returns, sft_overrides
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_oes.online_es import run_online_es, validate_oes_config

# The runs below need a policy that succeeds now and then (Omega needs |S| > 2|F|), so they share
# one small SFT baseline trained once per module; the config checks never train and get 4 demos.
RUN_SFT = ("demos.num_demos=8", "train.steps=600")


@pytest.fixture(scope="module")
def sft_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("sft_cache")


def _cfg(tmp_path, *overrides, cache=None):
    if cache is None:
        return recipe_cfg("oes_maniskill", tmp_path, *overrides, max_episode_steps=90)
    return recipe_cfg("oes_maniskill", cache, *overrides, size=RUN_SFT, max_episode_steps=90)


def test_default_config_composes_with_the_sft_section():
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose(config_name="oes_maniskill")
    assert cfg.sft.env.env_id == "PushCube-v1" and cfg.oes.omega_size == 400
    assert cfg.oes.target == "perturbed" and cfg.oes.feedback == "failure_aware"
    assert cfg.oes.lr == 1e-4 and cfg.oes.step_check.z == 2.0 and cfg.eval.clip_actions is True
    assert cfg.env.max_episode_steps == cfg.sft.env.max_episode_steps
    validate_oes_config(cfg)
    # the benchmarks' small-Omega reference setting composes on top of it
    from torchrl_oes.online_es import SMALL_OMEGA_OVERRIDES

    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        small = compose(config_name="oes_maniskill", overrides=list(SMALL_OMEGA_OVERRIDES))
    assert (small.oes.omega_size, small.oes.sigma, small.oes.lr, small.oes.target) == (10, 0.05, 1e-6, "executed")
    assert small.oes.step_check.z is None  # measured without the check
    validate_oes_config(small)
    # and so does the previous default (Adam 1e-5, no check), which older README results name
    from torchrl_oes.online_es import ADAM_1E5_OVERRIDES

    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        old = compose(config_name="oes_maniskill", overrides=list(ADAM_1E5_OVERRIDES))
    assert (old.oes.lr, old.oes.step_check.z, old.oes.omega_size) == (1e-5, None, 400)
    assert old.eval.clip_actions is False and small.eval.clip_actions is False  # measured unclipped


def test_the_long_experiment_is_the_measured_20_update_command():
    # +experiment=long must stay the command line the README's 20-update results were measured with
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        base = compose(config_name="oes_maniskill")
        long = compose(config_name="oes_maniskill", overrides=["+experiment=long"])
        measured = compose(config_name="oes_maniskill", overrides=[
            "oes.num_updates=20", "oes.lr_schedule=step", "oes.lr_milestones=[12]", "oes.actor_checkpoints=[12,16]",
            "oes.keep_best=true", "oes.step_check.final=true", "eval.every=4"])
    assert OmegaConf.to_container(long) == OmegaConf.to_container(measured) != OmegaConf.to_container(base)
    assert long.oes.lr == 1e-4 and long.oes.omega_size == 400 and long.oes.sigma == 0.02  # the default's
    validate_oes_config(long)


def test_the_long_centered_experiment_is_the_measured_command():
    # +experiment=long_centered must stay the command line its README results were measured with
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        long = compose(config_name="oes_maniskill", overrides=["+experiment=long"])
        centered = compose(config_name="oes_maniskill", overrides=["+experiment=long_centered"])
        measured = compose(config_name="oes_maniskill", overrides=[
            "oes.num_updates=20", "oes.lr=3e-5", "oes.lr_schedule=constant", "oes.actor_checkpoints=[12,16]",
            "oes.keep_best=true", "oes.step_check.final=true", "oes.feedback_baseline=mean", "eval.every=4"])
    assert OmegaConf.to_container(centered) == OmegaConf.to_container(measured) != OmegaConf.to_container(long)
    assert centered.oes.omega_size == 400 and centered.oes.sigma == 0.02 and centered.oes.feedback == "failure_aware"
    validate_oes_config(centered)


@pytest.mark.parametrize(
    "override, match",
    [
        ("oes.sigma=0", "oes.sigma must be a finite number > 0"),
        ("oes.lr=inf", "oes.lr must be a finite number > 0, got inf"),
        ("oes.lr=abc", "oes.lr must be a finite number > 0, got 'abc'"),
        ("logger.backend=bogus", "logger.backend must be one of"),
        ("eval.seed=-1", "eval.seed must be an int >= 0"),
        ("env.num_envs=2.5", "env.num_envs must be an int >= 1, got 2.5"),
        ("env.parallel=maybe", "env.parallel must be true or false"),
        ("env.max_episode_steps=0", "env.max_episode_steps must be an int >= 1"),
        ("env.scenes.mode=pool env.scenes.order=bogus", "env.scenes: .*order"),
        ("env.scenes.mode=pool env.scenes.num_scenes=0", "env.scenes.num_scenes must be an int >= 1"),
        ("oes.feedback=binary", "oes.feedback must be"),
        ("oes.feedback_baseline=median", "oes.feedback_baseline must be null, none or mean"),
        ("oes.optimizer=lbfgs", "oes.optimizer must be"),
        ("oes.num_updates=0", "oes.num_updates must be"),
        ("env.scenes.mode=sometimes", "env.scenes.mode must be"),
        ("oes.lr_schedule=exponential", "oes.lr_schedule must be"),
        ("oes.lr_schedule=step", "oes.lr_schedule=step needs oes.lr_milestones"),
        ("oes.lr_schedule=step oes.lr_milestones=[12,4]", "oes.lr_schedule=step needs oes.lr_milestones"),
        ("oes.lr_schedule=step oes.lr_milestones=[12] oes.lr_gamma=0", "oes.lr_gamma must be in"),
        ("oes.lr_schedule=plateau oes.lr_gamma=1.5", "oes.lr_gamma must be in"),
        ("oes.lr_schedule=plateau oes.lr_patience=0", "oes.lr_patience must be an int >= 1"),
        ("oes.lr_schedule=plateau oes.lr_restore_best=maybe", "oes.lr_restore_best must be true or false"),
        ("oes.actor_checkpoints=4", "oes.actor_checkpoints must be a list of update counts"),
        ("oes.keep_best=maybe", "oes.keep_best must be true or false"),
        ("oes.in_flight_only=maybe", "oes.in_flight_only must be true or false"),
        ("oes.actor_checkpoints=[0]", "oes.actor_checkpoints must be a list of update counts"),
        ("oes.resume=maybe", "oes.resume must be"),
        ("oes.resume_optimizer=maybe", "oes.resume_optimizer must be true or false"),
        ("oes.checkpoint_every=-1", "oes.checkpoint_every must be"),
        ("oes.success=sometimes", "oes.success must be once"),
        ("eval.clip_actions=maybe", "eval.clip_actions must be true or false"),
        ("eval.every_chunks=0", "eval.every_chunks must be null or an int >= 1"),
        ("eval.every_chunks=1.5", "eval.every_chunks must be null or an int >= 1"),
        ("eval.every=-2", "eval.every must be an int >= 0"),
        ("oes.max_chunks=0", "oes.max_chunks must be null or an int >= 1"),
        ("oes.num_updates=true", "oes.num_updates must be an int >= 1"),
        ("oes.omega_size=true", "oes.omega_size must be an int >= 1"),
        ("oes.seed=abc", "oes.seed must be an int >= 0"),
        ("eval.num_envs=0", "eval.num_envs must be an int >= 1"),
        ("oes.step_check.z=2 oes.step_check.max_retries=true", "max_retries must be an int >= 0"),
        ("eval.every=true", "eval.every must be an int >= 0"),
        ("oes.judge_window=all", "oes.judge_window must be one of finished, cohort"),
        ("oes.step_check.z=-1", "oes.step_check.z must be >= 0"),
        ("oes.step_check.z=2 oes.step_check.shrink=1.5", "oes.step_check.shrink must be in"),
        ("oes.step_check.z=2 oes.max_staleness=null", "oes.step_check needs a bounded oes.max_staleness"),
        ("oes.step_check.z=2 oes.step_check.final=sometimes", "oes.step_check.final must be true or false"),
        ("oes.step_check.z=null oes.step_check.final=true", "oes.step_check.final=true judges the last step"),
        ("oes.grad_clip=-1", "oes.grad_clip must be > 0 or null"),
        ("oes.success_fraction=0.5", "invalid sampler settings"),
        ("oes.max_episodes_without_fill=0", "invalid sampler settings"),
        ("oes.noise=smoth", "invalid perturbation settings"),
        ("oes.smoothing=cubic", "invalid perturbation settings"),
        ("oes.sigma_end=0.01 oes.anneal_updates=0", "invalid perturbation settings"),
        ("oes.sigma_steps=[0.01] oes.sigma_end=0.01", "two sigma schedules"),
        ("oes.lr_schedule=plateau oes.max_staleness=null oes.step_check.z=null",
         "oes.lr_schedule=plateau with oes.lr_restore_best=true needs a bounded"),
        ("oes.smoothing=poly sft.policy.chunk_size=3", "needs a chunk of more than 3 steps, got H=3"),
        ("oes.smoothing=spline sft.policy.chunk_size=3", "num_knots=4 needs H >= num_knots, got H=3"),
        ("oes.sigma_steps=[0.01,0]", "oes.sigma_steps must be null or a non-empty list"),
        ("oes.sigma_steps=[]", "oes.sigma_steps must be null or a non-empty list"),
        ("oes.sigma_steps=0.01", "oes.sigma_steps must be null or a non-empty list"),
    ],
)
def test_bad_config_fails_before_work(tmp_path, override, match):
    cfg = _cfg(tmp_path, *override.split())
    with pytest.raises(ValueError, match=match):
        run_online_es(cfg, run_dir=tmp_path / "run")
    assert not (tmp_path / "demos").exists()  # nothing was generated


def test_non_finite_weights_stop_the_run_before_anything_saves_them(tmp_path, sft_cache, monkeypatch):
    from torchrl_oes.online_es import STATE_FILE
    from torchrl_oes.sft import load_or_train_sft

    cfg = _cfg(tmp_path, "oes.num_updates=2", "oes.omega_size=1", "oes.success_fraction=1.0",
               "oes.max_episodes_without_fill=40", "env.num_envs=1", "eval.every=0", "eval.final_episodes=0",
               "oes.step_check.z=null", "logger.backend=none", cache=sft_cache)
    load_or_train_sft(cfg.sft)  # the SFT baseline first (the poisoned step would stop its training instead)
    poison_adam(monkeypatch, first=2)  # the second update blows up
    with pytest.raises(FloatingPointError, match="update 2 .*made the policy's weights non-finite.*after update 1"):
        run_online_es(cfg, run_dir=tmp_path / "run")
    # the state saved after update 1 is kept, with finite weights (a resume goes on from there)
    state = torch.load(tmp_path / "run" / STATE_FILE, weights_only=True)
    assert state["updates"] == 1
    assert all(torch.isfinite(v).all() for v in state["actor"].values() if v.is_floating_point())


def test_recipe_runs_end_to_end(tmp_path, sft_cache, monkeypatch):
    from torchrl_oes import evaluation

    evaluated = []  # (label, episodes) of every evaluation actually run
    evaluate_policy = evaluation.evaluate_policy

    def counting(policy, env, *, num_episodes, label, **kwargs):
        evaluated.append((label, num_episodes))
        return evaluate_policy(policy, env, num_episodes=num_episodes, label=label, **kwargs)

    monkeypatch.setattr(evaluation, "evaluate_policy", counting)  # run_online_es imports it per call
    cfg = _cfg(
        tmp_path, "oes.num_updates=2", "oes.omega_size=1", "oes.success_fraction=1.0",
        "oes.max_episodes_without_fill=40", "env.num_envs=1", "eval.every=1", "eval.episodes=1",
        "eval.final_episodes=2", "logger.backend=csv", "oes.lr_schedule=cosine",
        cache=sft_cache,
    )
    sigma = cfg.oes.sigma
    summary = run_online_es(cfg, run_dir=tmp_path / "run")
    run = tmp_path / "run"
    assert (run / "summary.json").is_file() and Path(summary["plot"]).is_file()
    assert json.loads((run / "summary.json").read_text())["updates"] == summary["updates"]
    assert set(summary["final"]) == {"baseline", "adapted"}
    for res in summary["final"].values():
        assert res["num_episodes"] == 2
    ckpt = torch.load(run / "oes_actor.pt", weights_only=True)
    assert summary["updates"] == 2, "the tiny run must reach its updates for the checks below to mean anything"
    assert ckpt["extra"]["oes_updates"] == summary["updates"]
    # the SFT metadata travels on whether the baseline was trained here (first use of the module's
    # cache) or loaded: the adapted checkpoint can be evaluated on its own
    assert ckpt["extra"]["env_id"] == "PushCube-v1" and ckpt["extra"]["chunk_size"] == cfg.sft.policy.chunk_size
    # the scene it was adapted on: the evaluation CLI's default "fixed" scene for this checkpoint
    assert ckpt["extra"]["train_scenes"] == {"mode": "fixed", "seed": cfg.env.scenes.seed}
    assert ckpt["extra"]["eval_fixed_scene_seed"] == cfg.env.scenes.seed
    # every Omega is judged on episodes of the policy that filled it, never on left-overs alone
    assert all(r["judged_episodes"] >= 1 for r in summary["train_stats"])
    first = summary["train_stats"][0]
    assert first["num_success"] == 1 and first["num_failure"] == 0
    assert first["drift"] < 1e-4  # fresh data: the regenerated chunk is the executed policy's
    assert first["noise_norm"] > 0
    assert first["feedback_baseline"] == 0.0  # J as given by default (oes.feedback_baseline=null)
    assert (run / "oes_maniskill" / "scalars" / "train" / "feedback_baseline.csv").is_file()
    # the training clock at each curve point, under the time/ prefix the other recipes use
    train_s = (run / "oes_maniskill" / "scalars" / "time" / "train_s.csv").read_text().split()
    assert len(train_s) == len(summary["curve"])
    # cosine schedule: the first update uses oes.lr, the second half of it (T_max = 2)
    assert first["lr"] == pytest.approx(cfg.oes.lr)
    assert summary["train_stats"][1]["lr"] == pytest.approx(0.5 * cfg.oes.lr)
    # one point per update; the last one is the final evaluation (not a second, smaller one)
    assert [p["update"] for p in summary["curve"]] == [0, 1, 2]
    assert [p["adapted"]["num_episodes"] for p in summary["curve"]] == [1, 1, 2]
    # the frozen baseline runs once per episode count (shared with the adapted policy before the
    # first update) and is reused after: 4 evaluations instead of 6
    assert [n for _, n in evaluated] == [1, 1, 2, 2] and evaluated[0][0] == "SFT@0"
    assert summary["curve"][1]["baseline"] == summary["curve"][0]["baseline"] == summary["curve"][0]["adapted"]
    csv_logs = list(run.rglob("*.csv"))
    assert csv_logs, "the TorchRL CSV logger wrote nothing"
    assert OmegaConf.select(cfg, "oes.sigma") == sigma  # the run leaves its config as it was


RESUME_RUN = (
    "oes.omega_size=1", "oes.success_fraction=1.0", "oes.max_episodes_without_fill=40",
    "env.num_envs=1", "eval.every=1", "eval.episodes=1", "eval.final_episodes=1",
    "logger.backend=csv", "oes.sigma_end=0.01", "oes.anneal_updates=4",
)


# one-trajectory Omegas, no evaluation, logging or step check: the quickest run that updates
QUIET_RUN = (
    "oes.omega_size=1", "oes.success_fraction=1.0", "oes.max_episodes_without_fill=40",
    "env.num_envs=1", "eval.every=0", "eval.final_episodes=0", "logger.backend=none",
    "oes.step_check.z=null",
)


def test_resume_auto_does_not_overwrite_a_finished_run_without_a_state(tmp_path):
    # a run saved with oes.checkpoint_every=0 leaves summary.json and no state: auto refuses
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text("{}")
    with pytest.raises(FileExistsError, match="holds a finished run .* without a training state"):
        run_online_es(_cfg(tmp_path, "oes.resume=auto", *QUIET_RUN), run_dir=run)
    assert (run / "summary.json").read_text() == "{}" and not (tmp_path / "demos").exists()


def _clock_per_update(monkeypatch, seconds: float):
    """online_es's clock, at a standstill but for ``seconds`` during each update (each OnlineESLoss call)."""
    from torchrl_oes import online_es
    from torchrl_oes.objectives.online_es import OnlineESLoss

    clock = fake_clock(monkeypatch, online_es)
    forward = OnlineESLoss.forward

    def timed(self, tensordict):
        clock.advance(seconds)
        return forward(self, tensordict)

    monkeypatch.setattr(OnlineESLoss, "forward", timed)
    return clock


def test_an_interrupted_run_resumes_from_its_training_state(tmp_path, sft_cache, monkeypatch):
    from torchrl_oes.online_es import STATE_FILE
    from torchrl_oes.transforms import LinearSigma

    _clock_per_update(monkeypatch, 3.0)  # each update takes 3 s, nothing else takes any time
    run = tmp_path / "run"
    # auto with nothing to resume: a fresh run, which saves its state after its update
    first = run_online_es(_cfg(tmp_path, "oes.num_updates=1", "oes.resume=auto", *RESUME_RUN,
                               cache=sft_cache), run_dir=run)
    assert first["updates"] == 1 and first["resumed"] == [] and first["state"] == str(run / STATE_FILE)
    saved = torch.load(run / STATE_FILE, weights_only=True)
    assert saved["updates"] == 1
    adapted = torch.load(run / "oes_actor.pt", weights_only=True)["state_dict"]
    torch.testing.assert_close(saved["actor"], adapted, rtol=0, atol=0)
    sft = torch.load(first["sft_checkpoint"], weights_only=True)["state_dict"]
    assert not all(torch.equal(sft[k], v) for k, v in adapted.items())  # the update moved it

    # resumed with nothing left to do: no collection, the saved weights are the adapted policy
    again = run_online_es(_cfg(tmp_path, "oes.num_updates=1", "oes.resume=true", *RESUME_RUN,
                               cache=sft_cache), run_dir=run)
    assert again["updates"] == 1 and again["resumed"] == [1] and again["episodes"] == first["episodes"]
    assert first["time"]["train_s"] == again["time"]["train_s"] == 3.0  # the saved clock, nothing added
    # exactly (one Adam step moves each weight by ~lr = 1e-5: inside assert_close's default atol)
    torch.testing.assert_close(torch.load(run / "oes_actor.pt", weights_only=True)["state_dict"], saved["actor"], rtol=0, atol=0)
    for key in ("num_success_once", "num_chunk_steps"):
        assert again["final"]["adapted"][key] == first["final"]["adapted"][key]

    # resumed with more updates: the first segment's update, curve and counters are kept
    second = run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.resume=true", *RESUME_RUN,
                                cache=sft_cache), run_dir=run)
    assert second["updates"] == 3 and second["resumed"] == [1, 1]
    assert second["train_stats"][0] == first["train_stats"][0]
    assert [p["update"] for p in second["curve"]] == [0, 1, 2, 3]
    assert second["curve"][:2] == first["curve"]
    assert second["episodes"] > first["episodes"] and second["chunks"] > first["chunks"]
    assert second["time"]["train_s"] == 3 * 3.0  # the first segment's clock went on: 1 + 2 updates
    # the sigma schedule and Adam's moments went on from the saved ones instead of restarting
    schedule = LinearSigma(0.02, 0.01, 4)
    # (each row: the sigma its Omega ran at, and the one after its update)
    assert [r["sigma"] for r in second["train_stats"]] == pytest.approx([schedule(u) for u in (0, 1, 2)])
    assert [r["sigma_next"] for r in second["train_stats"]] == pytest.approx([schedule(u) for u in (1, 2, 3)])
    sigma_log = (run / "oes_maniskill" / "scalars" / "train" / "sigma.csv").read_text().split()
    assert [float(line.split(",")[1]) for line in sigma_log] == pytest.approx([schedule(u) for u in (0, 1, 2)])
    saved = torch.load(run / STATE_FILE, weights_only=True)
    assert int(saved["perturbation"]["update_idx"]) == 3
    # the sampler's totals went on too: three one-trajectory Omegas over the two segments
    assert saved["sampler_counters"]["num_consumed"] == 3
    assert {int(s["step"]) for s in saved["optimizer"]["state"].values()} == {3}
    # the frozen baseline's final evaluation was reused, not run again
    assert second["final"]["baseline"] == first["final"]["baseline"]
    steps = [int(line.split(",")[0]) for line in
             (run / "oes_maniskill" / "scalars" / "loss" / "oes.csv").read_text().split()]
    assert steps == [1, 2, 3]  # the CSV logger's rows go on where the first segment stopped
    with pytest.raises(ValueError, match="the state has 3 updates, oes.num_updates=2"):
        run_online_es(_cfg(tmp_path, "oes.num_updates=2", "oes.resume=true", *RESUME_RUN,
                           cache=sft_cache), run_dir=run)


def test_resume_can_restart_the_optimizer_moments_and_change_the_lr(tmp_path, sft_cache):
    from torchrl_oes import online_es
    from torchrl_oes.online_es import STATE_FILE

    args = QUIET_RUN
    kept, reset = tmp_path / "kept", tmp_path / "reset"
    run_online_es(_cfg(tmp_path, "oes.num_updates=2", *args, cache=sft_cache), run_dir=kept)
    reset.mkdir()
    (reset / STATE_FILE).write_bytes((kept / STATE_FILE).read_bytes())
    at_two = torch.load(kept / STATE_FILE, weights_only=True)
    a = run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.resume=true", *args, cache=sft_cache), run_dir=kept)
    b = run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.resume=true", "oes.resume_optimizer=false", *args,
                           cache=sft_cache), run_dir=reset)
    assert a["optimizer_resets"] == [] and b["optimizer_resets"] == [2]
    sa, sb = (torch.load(r / STATE_FILE, weights_only=True) for r in (kept, reset))
    assert {int(s["step"]) for s in sa["optimizer"]["state"].values()} == {3}
    assert {int(s["step"]) for s in sb["optimizer"]["state"].values()} == {1}  # counted from the reset
    assert sb["optimizer_resets"] == [2]
    # the same episodes (RNGs and sampler went on alike), one different step
    assert a["train_stats"][2]["episodes"] == b["train_stats"][2]["episodes"]
    assert a["train_stats"][2]["loss_oes"] == pytest.approx(b["train_stats"][2]["loss_oes"])
    moved = {k: (sa["actor"][k] - at_two["actor"][k]).abs().max().item() for k in at_two["actor"]}
    moved_reset = {k: (sb["actor"][k] - at_two["actor"][k]).abs().max().item() for k in at_two["actor"]}
    assert any(abs(moved[k] - moved_reset[k]) > 1e-9 for k in moved)
    # a fresh Adam's first step moves each stepped weight by lr (1e-4) exactly: m / sqrt(v) = sign(g)
    assert max(moved_reset.values()) == pytest.approx(1e-4, rel=1e-3)

    # the lr may change on resume (not under the cosine schedule): the resumed steps use the new one
    relr = tmp_path / "relr"
    relr.mkdir()
    (relr / STATE_FILE).write_bytes((reset / STATE_FILE).read_bytes())  # the state after 3 updates
    c = run_online_es(_cfg(tmp_path, "oes.num_updates=4", "oes.resume=true", "oes.lr=3e-5",
                           "oes.resume_optimizer=false", *args, cache=sft_cache), run_dir=relr)
    assert c["lr_changes"] == [{"after_update": 3, "from": 1e-4, "to": 3e-5}] and c["optimizer_resets"] == [2, 3]
    assert [r["lr"] for r in c["train_stats"]] == pytest.approx([1e-4, 1e-4, 1e-4, 3e-5])
    sc = torch.load(relr / STATE_FILE, weights_only=True)
    assert max((sc["actor"][k] - sb["actor"][k]).abs().max().item() for k in sb["actor"]) == pytest.approx(3e-5, rel=1e-3)
    cosine = _cfg(tmp_path, "oes.lr=3e-5", "oes.lr_schedule=cosine", *args)
    saved = {**sb, "config": {**sb["config"], "oes": {**sb["config"]["oes"], "lr_schedule": "cosine"}}}
    assert [p for p in online_es.resume_mismatches(saved, cosine) if p.startswith("oes.lr:")]


def test_a_resume_with_other_eval_envs_evaluates_the_baseline_again(tmp_path, sft_cache, monkeypatch):
    """The saved baseline results are reused only on the same episodes: same clip, same eval.num_envs."""
    from torchrl_oes import evaluation

    one = ("oes.num_updates=1", *RESUME_RUN)
    run_online_es(_cfg(tmp_path, *one, cache=sft_cache), run_dir=tmp_path / "run")
    calls = []
    real = evaluation.evaluate_policy
    monkeypatch.setattr(evaluation, "evaluate_policy", lambda *a, **k: calls.append(k.get("num_envs")) or real(*a, **k))
    # nothing left to train: the final evaluation alone, the baseline's reused
    run_online_es(_cfg(tmp_path, *one, "oes.resume=true", cache=sft_cache), run_dir=tmp_path / "run")
    reused = len(calls)
    calls.clear()
    again = run_online_es(_cfg(tmp_path, *one, "oes.resume=true", "eval.num_envs=2", cache=sft_cache),
                          run_dir=tmp_path / "run")
    assert len(calls) == reused + 1  # the baseline is evaluated again, on the new env count's episodes
    assert again["final"]["baseline"]["num_episodes"] == 1


def test_sigma_steps_run_each_update_at_its_own_sigma(tmp_path, sft_cache):
    """oes.sigma_steps: update k at the k-th sigma; up to where they agree, the linear anneal's run bit for bit."""
    from torchrl_oes import online_es
    from torchrl_oes.online_es import STATE_FILE

    steps = run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.sigma=0.02", "oes.sigma_steps=[0.01,0.005]",
                               *QUIET_RUN, cache=sft_cache), run_dir=tmp_path / "steps")
    assert [r["sigma"] for r in steps["train_stats"]] == pytest.approx([0.02, 0.01, 0.005])  # a float32 buffer
    assert [r["sigma_next"] for r in steps["train_stats"]] == pytest.approx([0.01, 0.005, 0.005])
    # LinearSigma(0.02, 0.01, 1) runs 0.02 then 0.01 exactly: the same two updates
    linear = run_online_es(_cfg(tmp_path, "oes.num_updates=2", "oes.sigma=0.02", "oes.sigma_end=0.01",
                                "oes.anneal_updates=1", *QUIET_RUN, cache=sft_cache), run_dir=tmp_path / "linear")
    assert linear["train_stats"][0] == steps["train_stats"][0]
    # the second update too; only the sigma after it differs (0.01 held vs the next step's 0.005)
    assert {**linear["train_stats"][1], "sigma_next": None} == {**steps["train_stats"][1], "sigma_next": None}
    # the schedule is part of the method: a resume with other steps is refused, one without the key is sigma_steps=null
    saved = torch.load(tmp_path / "steps" / STATE_FILE, weights_only=True)
    other = _cfg(tmp_path, "oes.num_updates=4", "oes.sigma=0.02", "oes.sigma_steps=[0.01,0.002]", *QUIET_RUN,
                 cache=sft_cache)
    assert [p for p in online_es.resume_mismatches(saved, other) if p.startswith("oes.sigma_steps")]
    old_state = torch.load(tmp_path / "linear" / STATE_FILE, weights_only=True)
    del old_state["config"]["oes"]["sigma_steps"]
    same = _cfg(tmp_path, "oes.num_updates=3", "oes.sigma=0.02", "oes.sigma_end=0.01", "oes.anneal_updates=1",
                *QUIET_RUN, cache=sft_cache)
    assert not online_es.resume_mismatches(old_state, same)


def test_step_lr_schedule_is_the_constant_run_resumed_at_the_lower_lr(tmp_path, sft_cache):
    """oes.lr_schedule=step == a constant-lr run resumed at its milestone with oes.lr = lr * gamma."""
    from torchrl_oes import online_es
    from torchrl_oes.online_es import STATE_FILE

    args = QUIET_RUN
    step_args = ("oes.lr_schedule=step", "oes.lr_milestones=[2]", "oes.lr_gamma=0.3", *args)
    step, chained = tmp_path / "step", tmp_path / "chained"
    a2 = run_online_es(_cfg(tmp_path, "oes.num_updates=2", *step_args, cache=sft_cache), run_dir=step)
    b2 = run_online_es(_cfg(tmp_path, "oes.num_updates=2", *args, cache=sft_cache), run_dir=chained)
    # up to its milestone the schedule is the constant lr: the same updates, bit for bit
    assert a2["train_stats"] == b2["train_stats"]
    sa, sb = (torch.load(r / STATE_FILE, weights_only=True) for r in (step, chained))
    assert all(torch.equal(sa["actor"][k], sb["actor"][k]) for k in sa["actor"])
    a2_actor = sa["actor"]
    # past it, the schedule (resumed: it goes on from the state) steps at lr * gamma, as the
    # constant run resumed with that lr does; the same resumed collection, so the same weights
    a3 = run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.resume=true", *step_args, cache=sft_cache),
                       run_dir=step)
    b3 = run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.resume=true", f"oes.lr={1e-4 * 0.3!r}", *args,
                            cache=sft_cache), run_dir=chained)
    assert [r["lr"] for r in a3["train_stats"]] == pytest.approx([1e-4, 1e-4, 3e-5])
    assert a3["train_stats"] == b3["train_stats"] and a3["lr_changes"] == [] and len(b3["lr_changes"]) == 1
    sa, sb = (torch.load(r / STATE_FILE, weights_only=True) for r in (step, chained))
    assert all(torch.equal(sa["actor"][k], sb["actor"][k]) for k in sa["actor"])
    # a changed lr or milestone is refused on resume (the schedule was laid out from them)
    for override, key in (("oes.lr=3e-5", "oes.lr:"), ("oes.lr_milestones=[3]", "oes.lr_milestones:")):
        assert [p for p in online_es.resume_mismatches(sa, _cfg(tmp_path, *step_args, override)) if p.startswith(key)]
    # in one run, several milestones: 1e-4, 1e-4, 3e-5, 9e-6; oes.actor_checkpoints keeps the
    # policy after update 2 beside the final one
    one = run_online_es(_cfg(tmp_path, "oes.num_updates=4", *step_args, "oes.lr_milestones=[2,3]",
                             "oes.actor_checkpoints=[2]", cache=sft_cache), run_dir=tmp_path / "one")
    assert [r["lr"] for r in one["train_stats"]] == pytest.approx([1e-4, 1e-4, 3e-5, 9e-6])
    from torchrl_oes.modules import FlowMatchingActor

    at_two = FlowMatchingActor.load_checkpoint(tmp_path / "one" / "oes_actor_2.pt")
    assert at_two.checkpoint_extra["oes_updates"] == 2 and not (tmp_path / "one" / "oes_actor_3.pt").exists()
    # the first two updates are the step run's above (same seed, same lr), bit for bit
    assert all(torch.equal(v, a2_actor[k]) for k, v in at_two.state_dict().items())
    final = FlowMatchingActor.load_checkpoint(tmp_path / "one" / "oes_actor.pt")
    assert not all(torch.equal(v, final.state_dict()[k]) for k, v in at_two.state_dict().items())


def test_keep_best_saves_the_policy_with_the_highest_online_success(tmp_path, sft_cache, monkeypatch):
    from torchrl_oes import evaluation
    from torchrl_oes.modules import FlowMatchingActor
    from torchrl_oes.online_es import BEST_ACTOR_FILE

    evaluated = {}  # label -> the weights of the policy the final evaluation ran
    evaluate_policy = evaluation.evaluate_policy

    def spy(policy, env, **kwargs):
        evaluated[kwargs["label"]] = {k: v.clone() for k, v in policy.state_dict().items()}
        return evaluate_policy(policy, env, **kwargs)

    monkeypatch.setattr(evaluation, "evaluate_policy", spy)  # run_online_es imports it when it runs
    run = tmp_path / "run"
    quiet = [o for o in QUIET_RUN if not o.startswith("eval.final_episodes=")]
    summary = run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.keep_best=true", "oes.actor_checkpoints=[1,2]",
                                 *quiet, "eval.final_episodes=2", "eval.baseline=false", cache=sft_cache), run_dir=run)
    # row u of train_stats was computed from the Omega the policy after u - 1 updates filled
    rates = [r["judged_successes"] / r["judged_episodes"] for r in summary["train_stats"]]
    best = summary["best"]
    assert best["online_success"] == pytest.approx(max(rates)) and best["update"] == rates.index(max(rates))
    assert best["checkpoint"] == str(run / BEST_ACTOR_FILE)
    saved = FlowMatchingActor.load_checkpoint(run / BEST_ACTOR_FILE)
    assert saved.checkpoint_extra["oes_updates"] == best["update"]
    assert saved.checkpoint_extra["best"]["judged_episodes"] == best["judged_episodes"]
    same = run / f"oes_actor_{best['update']}.pt" if best["update"] else Path(summary["sft_checkpoint"])
    expected = torch.load(same, weights_only=False)["state_dict"]
    assert all(torch.equal(v, expected[k]) for k, v in saved.state_dict().items())
    assert "best online success" in summary["table"]
    # the last policy was never judged (no oes.step_check.final), so the kept one differs from it and
    # the final evaluation runs both on the same episodes: the last as "adapted", the kept as "kept"
    assert best["same_as_last"] is False and set(summary["final"]) == {"adapted", "kept"}
    label = f"kept best (after {best['update']} updates)"
    assert summary["final"]["kept"]["label"] == label and summary["final"]["kept"]["num_episodes"] == 2
    assert all(torch.equal(v, expected[k]) for k, v in evaluated[label].items())
    last = torch.load(run / "oes_actor.pt", weights_only=False)["state_dict"]
    assert all(torch.equal(v, last[k]) for k, v in evaluated["Online-ES (3 updates)"].items())
    assert label in summary["table"]
    # what the run was computed with: the SFT baseline's weights and the software stack
    from torchrl_oes.sft import weights_fingerprint

    sft = torch.load(summary["sft_checkpoint"], weights_only=False)["state_dict"]
    assert summary["sft_fingerprint"] == weights_fingerprint(sft)
    from importlib.metadata import version

    assert summary["provenance"]["packages"]["torchrl"] == version("torchrl")


def test_plateau_restarts_from_the_best_policy_at_a_lower_lr(tmp_path, sft_cache, monkeypatch):
    from torchrl_oes import online_es
    from torchrl_oes.modules import FlowMatchingActor

    observed = []  # the real (successes, episodes) of every judged policy
    observe = online_es.PlateauRestart.observe

    def scripted(self, successes, episodes, update=None):
        # the SFT policy scores best (a perfect Omega), every policy after it worse: with
        # patience 2 the second stalled one (after 2 updates) triggers the restart
        observed.append((successes, episodes))
        return observe(self, *((episodes, episodes) if len(observed) == 1 else (0, episodes)), update=update)

    monkeypatch.setattr(online_es.PlateauRestart, "observe", scripted)
    run = tmp_path / "run"
    summary = run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.lr_schedule=plateau", "oes.lr_patience=2",
                                 "oes.lr=1e-5", "oes.lr_gamma=0.5", "oes.actor_checkpoints=[2]", "oes.checkpoint_every=1",
                                 *QUIET_RUN, cache=sft_cache), run_dir=run)
    assert summary["updates"] == 3 and len(observed) == 4  # 3 updates + the restart's Omega
    assert [r["lr"] for r in summary["train_stats"]] == pytest.approx([1e-5, 1e-5, 5e-6])
    restart = summary["lr_restarts"]
    assert [(r["after_update"], r["best_update"], r["restored"]) for r in restart] == [(2, 0, True)]
    assert "lr 1e-05 -> 5e-06, back to the policy after 0" in summary["table"]
    # the third update was taken from the SFT weights, not from the policy after 2 updates: one
    # Adam step moves a weight by at most ~lr (1.01 lr at Adam's third step), here 5e-6
    sft = torch.load(summary["sft_checkpoint"], weights_only=False)["state_dict"]
    after2 = FlowMatchingActor.load_checkpoint(run / "oes_actor_2.pt").state_dict()
    final = FlowMatchingActor.load_checkpoint(run / "oes_actor.pt").state_dict()

    def moved(weights):
        return max(float((v.float() - sft[k].float()).abs().max()) for k, v in weights.items())

    assert moved(final) <= 5.1e-6 < moved(after2)
    # each finished episode is judged at most once: the stalled policy's Omega was not used
    judged = [r["judged_episodes"] for r in summary["train_stats"]]
    assert sum(judged) + observed[2][1] <= summary["episodes"]
    saved = torch.load(run / online_es.STATE_FILE, weights_only=False)
    assert saved["plateau"]["best"] == (observed[0][1], observed[0][1]) and len(saved["plateau"]["restarts"]) == 1


def test_step_check_backtracks_a_rejected_step_and_discards_its_episodes(tmp_path, sft_cache, monkeypatch):
    from torchrl_oes import online_es

    calls = []  # (p0, n0, p, n) of every comparison the check made

    def rejects(p0, n0, p, n, z):
        calls.append((p0, n0, p, n))
        return len(calls) == 1  # the first step is rejected, everything after is accepted

    monkeypatch.setattr(online_es.SuccessStepCheck, "rejects", staticmethod(rejects))
    run = tmp_path / "run"
    first = run_online_es(_cfg(tmp_path, "oes.num_updates=2", "oes.step_check.z=2.0", *RESUME_RUN,
                               cache=sft_cache), run_dir=run)
    assert first["updates"] == 2
    # judged after update 1 (rejected: shrunk to half) and after the backtrack (accepted); the
    # first Omega, the SFT policy's, had nothing to be compared with
    assert len(calls) == 2
    assert [(r["after_update"], r["verdict"], r["step_scale"]) for r in first["rejections"]] == [(1, "backtrack", 0.5)]
    assert all("rejected" not in row for row in first["train_stats"])  # one row per update
    # each finished episode is judged at most once: the rejected policy's episodes are not reused
    judged = [r["judged_episodes"] for r in first["train_stats"]] + [r["judged_episodes"] for r in first["rejections"]]
    assert all(n >= 1 for n in judged) and sum(judged) <= first["episodes"]
    saved = torch.load(run / online_es.STATE_FILE, weights_only=True)
    assert saved["sampler_version"] == 2 + 2  # 2 updates, one discard past max_staleness = 1
    assert saved["step_check"]["num_rejected"] == 1 and saved["step_check"]["scale"] == 1.0
    # the check's state and its rejections go on in a resumed run
    second = run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.step_check.z=2.0", "oes.resume=true",
                                *RESUME_RUN, cache=sft_cache), run_dir=run)
    assert second["updates"] == 3 and second["rejections"] == first["rejections"] and len(calls) == 3
    assert torch.load(run / online_es.STATE_FILE, weights_only=True)["sampler_version"] == 3 + 2
    # a run saved before the check existed resumes as one without it; switching it on is refused
    del saved["config"]["oes"]["step_check"]
    problems = online_es.resume_mismatches(saved, _cfg(tmp_path, "oes.step_check.z=2.0", *RESUME_RUN))
    assert "oes.step_check.z: None in the state, 2.0 now" in problems
    off = _cfg(tmp_path, "oes.step_check.z=null", *RESUME_RUN)
    assert not [p for p in online_es.resume_mismatches(saved, off) if "step_check" in p]


def test_final_check_judges_the_last_step_and_reverts_a_rejected_one(tmp_path, sft_cache, monkeypatch):
    from torchrl_oes import online_es

    calls = []

    def rejects(p0, n0, p, n, z):
        calls.append((p0, n0, p, n))
        return True  # every tested step is rejected

    monkeypatch.setattr(online_es.SuccessStepCheck, "rejects", staticmethod(rejects))
    run = tmp_path / "run"
    cfg = _cfg(tmp_path, "oes.num_updates=1", "oes.step_check.z=2.0", "oes.step_check.max_retries=0",
               "oes.step_check.final=true", *RESUME_RUN, cache=sft_cache)
    summary = run_online_es(cfg, run_dir=run)
    # the one update's step was judged (rejected: max_retries=0 -> back to the SFT weights), and the
    # reverted point's rate accepted as it is: the run ends there
    assert summary["updates"] == 1 and len(calls) == 1
    assert [(r["after_update"], r["verdict"]) for r in summary["rejections"]] == [(1, "revert")]
    assert summary["final_check"]["after_update"] == 1 and summary["final_check"]["step_scale"] == 0.0
    adapted = torch.load(run / "oes_actor.pt", weights_only=True)["state_dict"]
    sft = torch.load(summary["sft_checkpoint"], weights_only=True)["state_dict"]
    assert all(torch.equal(adapted[k], sft[k]) for k in sft)  # the rejected last step is gone
    # a finished, judged run resumed with the same length collects nothing more
    again = run_online_es(_cfg(tmp_path, "oes.num_updates=1", "oes.step_check.z=2.0",
                               "oes.step_check.max_retries=0", "oes.step_check.final=true",
                               "oes.resume=true", *RESUME_RUN, cache=sft_cache), run_dir=run)
    assert len(calls) == 1 and again["episodes"] == summary["episodes"]
    assert again["final_check"] == summary["final_check"]
    # without the final check the last step stands unjudged
    calls.clear()
    plain = run_online_es(_cfg(tmp_path, "oes.num_updates=1", "oes.step_check.z=2.0", *RESUME_RUN,
                               cache=sft_cache), run_dir=tmp_path / "plain")
    assert calls == [] and plain["final_check"] is None and plain["rejections"] == []


def test_resume_refuses_a_changed_method_before_any_work(tmp_path, sft_cache):
    from torchrl_oes.online_es import STATE_FILE

    run = tmp_path / "run"
    with pytest.raises(FileNotFoundError, match="oes.resume=true, but there is no training state"):
        run_online_es(_cfg(tmp_path, "oes.resume=true", *RESUME_RUN, cache=sft_cache), run_dir=run)
    assert not run.exists()
    run_online_es(_cfg(tmp_path, "oes.num_updates=1", *RESUME_RUN, cache=sft_cache), run_dir=run)
    before = (run / STATE_FILE).read_bytes()
    with pytest.raises(ValueError, match=r"cannot resume(.|\n)*oes.sigma: 0.02 in the state, 0.05 now"):
        run_online_es(_cfg(tmp_path, "oes.num_updates=2", "oes.resume=true", "oes.sigma=0.05",
                           *RESUME_RUN, cache=sft_cache), run_dir=run)
    with pytest.raises(ValueError, match="cosine lr schedule spans oes.num_updates"):
        run_online_es(_cfg(tmp_path, "oes.num_updates=2", "oes.resume=true", "oes.lr_schedule=cosine",
                           *RESUME_RUN, cache=sft_cache), run_dir=run)
    assert (run / STATE_FILE).read_bytes() == before  # nothing saved was touched


def test_a_given_checkpoint_is_adapted_without_demos_or_sft(tmp_path, sft_cache):
    from torchrl_oes.modules import FlowMatchingActor
    from torchrl_oes.sft import load_or_train_sft

    _, path, _ = load_or_train_sft(_cfg(tmp_path, cache=sft_cache).sft)  # the module's cached baseline
    fresh = tmp_path / "fresh_cache"  # demos / SFT caches that must stay untouched
    cfg = _cfg(tmp_path, f"base_checkpoint='{path}'", "oes.num_updates=1", "oes.omega_size=1",
               "oes.success_fraction=1.0", "oes.max_episodes_without_fill=40", "env.num_envs=1",
               "eval.every=0", "eval.final_episodes=1", "logger.backend=none", cache=fresh)
    summary = run_online_es(cfg, run_dir=tmp_path / "run")
    assert not fresh.exists(), "a base checkpoint must not make demos or train an SFT baseline"
    assert summary["updates"] == 1 and summary["sft_checkpoint"] == str(path)
    assert summary["final"]["baseline"]["label"] == "baseline (base, no updates)"
    base = torch.load(path, weights_only=True)["state_dict"]
    adapted = torch.load(summary["checkpoint"], weights_only=True)["state_dict"]
    moved = max(float((adapted[k].float() - base[k].float()).abs().max()) for k in base)
    assert 0 < moved < 1e-3  # one small step away from the given weights, not from a fresh net

    # a checkpoint of another env / control mode, or no such file: one clear error, before any env
    other = tmp_path / "other.pt"
    actor = FlowMatchingActor.load_checkpoint(path)
    actor.save_checkpoint(other, extra={**actor.checkpoint_extra, "env_id": "PullCube-v1"})
    with pytest.raises(ValueError, match=r"env_id='PullCube-v1' \(the recipe runs 'PushCube-v1'\)"):
        run_online_es(_cfg(tmp_path, f"base_checkpoint='{other}'", cache=fresh), run_dir=tmp_path / "r2")
    with pytest.raises(FileNotFoundError, match="base_checkpoint: no such file"):
        run_online_es(_cfg(tmp_path, f"base_checkpoint='{tmp_path / 'nope.pt'}'", cache=fresh),
                      run_dir=tmp_path / "r3")
    assert not fresh.exists() and not (tmp_path / "r3").exists()


def _gpu_sim_ready() -> bool:
    if not torch.cuda.is_available():
        return False
    from torchrl_oes.envs import physx_gpu_library

    return physx_gpu_library()[1]


@pytest.mark.gpu
@pytest.mark.skipif(not _gpu_sim_ready(), reason="needs CUDA and SAPIEN's PhysX GPU library")
def test_recipe_on_the_gpu_sim_fills_omega_from_one_batched_env(tmp_path, sft_cache):
    # 64 envs of one batched physx_cuda env: Omega (16 successful trajectories) fills
    # within a few collector batches; the policy, storage and loss on cuda; SFT made in a child
    cfg = _cfg(
        tmp_path, "env.sim_backend=physx_cuda", "env.num_envs=64", "eval.num_envs=64",
        "oes.num_updates=2", "oes.omega_size=16", "oes.success_fraction=1.0",
        "oes.max_episodes_without_fill=2000", "eval.every=0", "eval.final_episodes=64",
        "logger.backend=none", cache=sft_cache,
    )
    summary = run_online_es(cfg, run_dir=tmp_path / "run")
    assert summary["updates"] == 2
    first = summary["train_stats"][0]
    assert first["num_trajectories"] == 16 and first["drift"] < 1e-4
    assert {r["num_episodes"] for r in summary["final"].values()} == {64}


def test_ablation_benchmark_runs_each_variant_with_one_baseline(tmp_path, sft_cache, monkeypatch):
    ablations = load_script("benchmarks/oes_ablations.py")
    argv = [
        "--variants", "omega1", "success_only", "sigma_anneal", "random_outcome", "--updates", "2",
        "--final-episodes", "2", "--num-envs", "1", "--eval-num-envs", "1", "--window", "2",
        "--out", str(tmp_path / "out"),
        "--sft", *sft_overrides(sft_cache, size=RUN_SFT, max_episode_steps=90),
        "--oes", "env.parallel=false", "oes.omega_size=1", "oes.success_fraction=1.0",
        "oes.max_episodes_without_fill=40",
    ]
    result = ablations.main(argv)
    runs = result["runs"]
    assert list(runs) == ["omega1", "success_only", "sigma_anneal", "random_outcome"]
    assert runs["random_outcome"]["oes_config"]["control"] == "random_outcome"
    assert runs["omega1"]["oes_config"]["control"] is None
    # the control's table row and plots name it as the control, not as the method
    assert runs["random_outcome"]["final"]["adapted"]["label"] == "outcome-blind control (2 updates)"
    assert runs["omega1"]["final"]["adapted"]["label"] == "Online-ES (2 updates)"
    # the no-update control is evaluated once (first variant), the adapted policy every time
    assert set(runs["omega1"]["final"]) == {"baseline", "adapted"}
    assert set(runs["success_only"]["final"]) == {"adapted"}
    assert result["baseline"] == runs["omega1"]["final"]["baseline"]
    # each variant ran with its own change on top of the shared overrides
    assert runs["success_only"]["oes_config"]["feedback"] == "success_only"
    # the ablations run on the small-Omega reference setting, not the recipe's large-Omega default
    assert runs["success_only"]["oes_config"]["lr"] == 1e-6 and runs["success_only"]["oes_config"]["target"] == "executed"
    assert runs["omega1"]["oes_config"]["feedback"] == "failure_aware"
    anneal = runs["sigma_anneal"]
    assert anneal["oes_config"]["sigma"] == 0.15 and anneal["oes_config"]["sigma_end"] == 0.05
    assert anneal["oes_config"]["anneal_updates"] == 2
    assert all(summary["updates"] == 2 for summary in runs.values())
    sig = [row["sigma"] for row in anneal["train_stats"]]
    assert sig == pytest.approx([0.15, 0.10])  # the sigma each Omega ran at
    assert anneal["train_stats"][-1]["sigma_next"] == pytest.approx(0.05)
    for summary in runs.values():
        assert 0 <= summary["online_successes"] <= summary["episodes"]
    assert "SFT baseline" in result["table"] and Path(result["plot"]).is_file()
    assert (tmp_path / "out" / "results.json").is_file()

    # --resume reuses finished variants whose config is the same and reruns the one that changed
    import torchrl_oes.online_es as online_es

    reran = []
    real_run = online_es.run_online_es

    def recording_run(cfg, *, run_dir, overwrite=False):
        reran.append(Path(run_dir).name)
        # the real run, into the folder that holds the variant's first run (replaced, not refused)
        return real_run(cfg, run_dir=run_dir, overwrite=overwrite)

    monkeypatch.setattr(online_es, "run_online_es", recording_run)
    again = ablations.main(argv + ["--resume", "--sigma-start", "0.2"])
    assert reran == ["sigma_anneal"]
    assert again["runs"]["omega1"]["final"] == runs["omega1"]["final"]
    assert again["runs"]["sigma_anneal"]["train_stats"][0]["sigma"] == pytest.approx(0.2)
    # a variant cut off before its record (a state, no variant.json) is run again under --resume
    reran.clear()
    (tmp_path / "out" / "omega1" / "variant.json").unlink()
    ablations.main(argv + ["--resume", "--sigma-start", "0.2", "--variants", "omega1", "sigma_anneal"])
    assert reran == ["omega1"]
    # without --resume the folder's runs are not deleted: refused before any run
    reran.clear()
    with pytest.raises(SystemExit, match="already holds runs of"):
        ablations.main(argv)
    assert reran == [] and (tmp_path / "out" / "omega1" / "summary.json").is_file()


def test_sft_baseline_can_be_made_in_a_child_process(tmp_path, sft_cache):
    # the GPU-sim route: demos (CPU PhysX) and SFT in a spawned child, the checkpoint loaded here
    from torchrl_oes.sft import load_sft_baseline

    cfg = _cfg(tmp_path, cache=sft_cache)
    child_actor, child_path, device = load_sft_baseline(cfg.sft, run_dir=tmp_path / "sft", isolate=True)
    assert device == torch.device("cpu")
    actor, path, _ = load_sft_baseline(cfg.sft, run_dir=tmp_path / "sft")  # in process: a cache hit
    assert child_path.is_file() and path.is_file()  # the run's copy (trained) or the cache's
    ref = actor.state_dict()
    assert ref.keys() == child_actor.state_dict().keys()
    for name, value in child_actor.state_dict().items():
        torch.testing.assert_close(value, ref[name], rtol=0, atol=0)
    assert child_actor.checkpoint_extra["env_id"] == cfg.sft.env.env_id


def test_baseline_evaluation_can_be_skipped(tmp_path, sft_cache):
    cfg = _cfg(
        tmp_path, "oes.num_updates=1", "oes.omega_size=1", "oes.success_fraction=1.0",
        "oes.max_episodes_without_fill=40", "env.num_envs=1", "eval.every=1", "eval.episodes=1",
        "eval.final_episodes=1", "eval.baseline=false", "logger.backend=none", cache=sft_cache,
    )
    summary = run_online_es(cfg, run_dir=tmp_path / "run")
    assert summary["updates"] == 1
    assert set(summary["final"]) == {"adapted"}
    assert all("baseline" not in p and "adapted" in p for p in summary["curve"])


def test_eval_clip_actions_reaches_every_evaluation_env(tmp_path, sft_cache, monkeypatch):
    from torchrl_oes import evaluation

    clips = []
    make = evaluation.make_policy_env

    def recording(*args, **kwargs):
        clips.append(kwargs.get("clip_actions"))
        return make(*args, **kwargs)

    monkeypatch.setattr(evaluation, "make_policy_env", recording)
    cfg = _cfg(
        tmp_path, "oes.num_updates=1", "oes.omega_size=1", "oes.success_fraction=1.0",
        "oes.max_episodes_without_fill=40", "env.num_envs=1", "eval.every=0", "eval.episodes=1",
        "eval.final_episodes=1", "logger.backend=none", cache=sft_cache,
    )
    assert cfg.eval.clip_actions is True  # the default: evaluated as the rollout env executes
    cfg.eval.clip_actions = False
    summary = run_online_es(cfg, run_dir=tmp_path / "run")
    assert summary["updates"] == 1 and set(summary["final"]) == {"baseline", "adapted"}
    assert clips == [None] * 2 and summary["eval_clip_actions"] is False  # only the simulator's bounds
    clips.clear()
    # resumed with the default: the saved (unclipped) baseline result is not reused for the
    # clipped evaluation; both policies run as trained
    cfg.eval.clip_actions, cfg.oes.resume, cfg.oes.num_updates = True, True, 2
    summary = run_online_es(cfg, run_dir=tmp_path / "run")
    assert summary["updates"] == 2 and summary["eval_clip_actions"] is True
    assert clips == [(-1.0, 1.0)] * 2  # the baseline and the adapted policy, both as trained


def test_failure_rate_lr_scales_with_the_failures_left():
    from torchrl_oes.online_es import failure_rate_lr

    assert failure_rate_lr(1e-4, 60, 100, 0.4) == pytest.approx(1e-4)  # as many failures as at first
    assert failure_rate_lr(1e-4, 90, 100, 0.4) == pytest.approx(2.5e-5)  # a quarter of them
    assert failure_rate_lr(1e-4, 0, 100, 0.4) == pytest.approx(1e-4)  # capped at lr
    assert failure_rate_lr(1e-4, 100, 100, 0.4) == 0.0
    assert failure_rate_lr(1e-4, 5, 5, 0.0) == pytest.approx(1e-4)  # no failures at first: lr
    with pytest.raises(ValueError, match="successes <= episodes"):
        failure_rate_lr(1e-4, 6, 5, 0.4)


def test_failure_rate_schedule_is_applied_and_survives_resume(tmp_path, sft_cache):
    from torchrl_oes.online_es import failure_rate_lr

    args = (*QUIET_RUN, "oes.lr_schedule=failure_rate")
    run = tmp_path / "run"
    first = run_online_es(_cfg(tmp_path, "oes.num_updates=2", *args, cache=sft_cache), run_dir=run)
    resumed = run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.resume=true", *args, cache=sft_cache),
                            run_dir=run)
    rows = resumed["train_stats"]
    assert first["updates"] == 2 and [r["update"] for r in rows] == [1, 2, 3]
    lr = 1e-4
    reference = 1 - rows[0]["judged_successes"] / rows[0]["judged_episodes"]
    assert rows[0]["lr"] == pytest.approx(lr)
    for row in rows[1:]:  # the reference is the first Omega's, also after the resume
        assert row["lr"] == pytest.approx(failure_rate_lr(lr, row["judged_successes"], row["judged_episodes"],
                                                          reference))
    assert torch.load(run / "oes_state.pt", weights_only=True)["failure_reference"] == pytest.approx(reference)


def test_pool_run_reports_a_per_scene_breakdown(tmp_path, sft_cache):
    cfg = _cfg(
        tmp_path, "oes.num_updates=1", "oes.omega_size=1", "oes.success_fraction=1.0",
        "oes.max_episodes_without_fill=40", "env.num_envs=1", "eval.every=0",
        "eval.final_episodes=4", "env.scenes.mode=pool", "env.scenes.num_scenes=2",
        "env.scenes.order=cycle", "logger.backend=none", cache=sft_cache,
    )
    summary = run_online_es(cfg, run_dir=tmp_path / "run")
    assert summary["updates"] == 1
    rows = summary["per_scene"]
    assert len(rows) == 2 and {r["baseline_n"] for r in rows} == {2}
    assert sum(r["adapted_n"] for r in rows) == 4
    assert Path(summary["per_scene_plot"]).is_file() and "per scene (2 scenes" in summary["table"]


def test_a_resumed_multi_task_run_starts_the_tasks_that_never_began(tmp_path, monkeypatch):
    from torchrl_oes import online_es

    seen = {}

    def fake_run(task_cfg, *, run_dir):  # what each task would be run with
        seen[task_cfg.sft.env.env_id] = task_cfg.oes.resume
        return {"updates": 1, "final": {}}

    monkeypatch.setattr(online_es, "run_online_es", fake_run)
    (tmp_path / "run" / "PushCube-v1").mkdir(parents=True)
    (tmp_path / "run" / "PushCube-v1" / online_es.STATE_FILE).write_bytes(b"")  # stopped in the first task
    cfg = _cfg(tmp_path, "oes.resume=true", "logger.backend=none", "tasks=[PushCube-v1,PullCube-v1]")
    online_es.run_online_es_tasks(cfg, run_dir=tmp_path / "run")
    assert seen == {"PushCube-v1": True, "PullCube-v1": "auto"}
    # no task begun: resume=true stays true everywhere (the first task says there is nothing to resume)
    seen.clear()
    (tmp_path / "other").mkdir()
    online_es.run_online_es_tasks(cfg, run_dir=tmp_path / "other")
    assert seen == {"PushCube-v1": True, "PullCube-v1": True}


def test_several_tasks_run_one_after_another_with_one_table(tmp_path):
    from torchrl_oes.online_es import run_online_es_tasks

    common = ("oes.num_updates=1", "oes.omega_size=1", "oes.success_fraction=1.0",
              "oes.max_episodes_without_fill=30", "env.num_envs=1", "eval.every=0",
              "eval.final_episodes=2", "logger.backend=none")
    bad = _cfg(tmp_path, *common, "tasks=[PushCube-v1,NoSuchTask-v1]")
    with pytest.raises(ValueError, match="tasks: 'NoSuchTask-v1': .*NoSuchTask-v1"):
        run_online_es_tasks(bad, run_dir=tmp_path / "bad")
    assert not (tmp_path / "demos").exists()  # checked before the first task started
    with pytest.raises(ValueError, match="run_online_es_tasks"):
        run_online_es(bad, run_dir=tmp_path / "bad")

    cfg = _cfg(tmp_path, *common, "tasks=[PushCube-v1,PullCube-v1]")
    result = run_online_es_tasks(cfg, run_dir=tmp_path / "run")
    assert list(result["tasks"]) == ["PushCube-v1", "PullCube-v1"]
    for task, summary in result["tasks"].items():
        assert summary["env_id"] == task and (tmp_path / "run" / task / "summary.json").is_file()
        assert summary["final"]["adapted"]["num_episodes"] == 2
    assert result["pooled"]["adapted"]["num_episodes"] == 4
    assert "PullCube-v1" in result["table"] and Path(result["plot"]).is_file()
    assert cfg.tasks is not None and cfg.sft.env.env_id == "PushCube-v1"  # the input is untouched


def test_task_bar_plot_leaves_out_a_series_that_was_not_evaluated(tmp_path, monkeypatch):
    """Several tasks with eval.baseline=false: Online-ES bars only, no empty SFT legend entry."""
    import matplotlib.pyplot as plt

    from torchrl_oes.online_es import _plot_tasks

    def res(rate):
        return {"success_once": rate, "success_once_ci": [rate - 0.1, rate + 0.1]}

    closed = []
    monkeypatch.setattr(plt, "close", closed.append)
    both = {t: {"final": {"adapted": res(0.8), "baseline": res(0.5)}} for t in ("A-v1", "B-v1")}
    _plot_tasks(both, tmp_path / "a.png")
    adapted_only = {t: {"final": {"adapted": res(0.8)}} for t in ("A-v1", "B-v1")}
    _plot_tasks(adapted_only, tmp_path / "b.png")
    labels = [[t.get_text() for t in fig.axes[0].get_legend().get_texts()] for fig in closed]
    assert labels == [["SFT baseline (no updates)", "Online-ES"], ["Online-ES"]]
    assert [len(fig.axes[0].patches) for fig in closed] == [4, 2]
    assert (tmp_path / "b.png").stat().st_size > 0
    # a rate near 100% (PullCube-v1 reaches 0.988): neither the legend nor a bar's label covers a bar
    near_one = {t: {"final": {"adapted": {"success_once": 0.99, "success_once_ci": [0.97, 0.995]},
                              "baseline": res(0.7)}} for t in ("A-v1", "B-v1")}
    _plot_tasks(near_one, tmp_path / "c.png")
    fig = closed[-1]
    ax = fig.axes[0]
    renderer = fig.canvas.get_renderer()
    legend = ax.get_legend().get_window_extent(renderer)
    bars = [patch.get_window_extent(renderer) for patch in ax.patches]
    assert not any(legend.overlaps(bar) for bar in bars)
    labels = [text for text in ax.texts if text.get_text()]
    assert sorted(t.get_text() for t in labels) == ["0.700", "0.700", "0.990", "0.990"]
    assert not any(t.get_window_extent(renderer).overlaps(bar) for t in labels for bar in bars)


def test_random_outcome_control_relabels_finished_episodes_only():
    from tensordict import TensorDict

    from torchrl_oes.online_es import randomize_outcomes

    key = ("next", "success")
    done = torch.tensor([True, False, True, False, True])

    def data(value):
        return TensorDict({"next": {"success": torch.full((5, 1), value)}}, batch_size=[5])

    td = data(True)
    randomize_outcomes(td, key, done, 0.0)
    assert td[key].squeeze(-1).tolist() == [False, True, False, True, False]
    td = data(False)
    randomize_outcomes(td, key, done, 1.0)
    assert td[key].squeeze(-1).tolist() == [True, False, True, False, True]
    # at rate 0.5 the finished episodes' labels are coin flips: independent of the true outcome
    big_done = torch.ones(4000, dtype=torch.bool)
    td = TensorDict({"next": {"success": torch.ones(4000, 1, dtype=torch.bool)}}, batch_size=[4000])
    randomize_outcomes(td, key, big_done, 0.5, generator=torch.Generator().manual_seed(0))
    assert 0.45 < td[key].float().mean().item() < 0.55


def test_unknown_control_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="oes.control must be"):
        validate_oes_config(_cfg(tmp_path, "oes.control=shuffle"))


def test_make_oes_env_closes_what_it_built_when_the_stack_fails(tmp_path, monkeypatch):
    import torchrl_oes.envs as envs

    from torchrl_oes.modules import make_flow_actor
    from torchrl_oes.online_es import make_oes_env

    built = record_returns(monkeypatch, envs, "make_maniskill_env")
    wrong = make_flow_actor(35, 3, 8, hidden=16, depth=1, num_steps=2)  # 3 actions, PushCube takes 4
    with pytest.raises(ValueError, match="action"):
        make_oes_env(_cfg(tmp_path, "env.num_envs=1"), wrong)
    assert len(built) == 1 and built[0].is_closed, "the rollout env built before the failure was left open"


def test_success_at_end_feedback_runs_episodes_to_the_horizon(tmp_path, sft_cache):
    from torchrl_oes.online_es import feedback_success_key, make_oes_env
    from torchrl_oes.sft import load_sft_baseline

    assert feedback_success_key(_cfg(tmp_path).oes) == ("next", "success")  # default: first success
    assert feedback_success_key(_cfg(tmp_path, "oes.mirrored=true").oes) == ("next", "success_once")
    cfg = _cfg(tmp_path, "oes.success=at_end", "env.num_envs=1", cache=sft_cache)
    validate_oes_config(cfg)
    assert feedback_success_key(cfg.oes) == ("next", "success_at_end")
    actor, _, _ = load_sft_baseline(cfg.sft, run_dir=tmp_path / "sft")
    env, _ = make_oes_env(cfg, actor)
    try:
        td = env.rollout(100, actor, break_when_any_done=True)
    finally:
        env.close()
    # the episode is not cut at a success: it runs its whole horizon, and J's key is in the data
    assert td.shape[-1] == -(-int(cfg.env.max_episode_steps) // actor.chunk_size)
    assert not td["next", "terminated"].any() and bool(td["next", "done"][..., -1, :].all())
    end, once = td["next", "success_at_end"], td["next", "success_once"]
    assert end.shape == td["next", "done"].shape
    assert bool((once | ~end).all())  # solved now implies solved at some step


def test_loss_target_follows_oes_target(tmp_path):
    from torchrl_oes.modules import make_flow_actor
    from torchrl_oes.online_es import make_oes_loss
    from torchrl_oes.transforms import TrajectoryPerturbation

    actor = make_flow_actor(obs_dim=3, action_dim=2, chunk_size=4)
    pert = TrajectoryPerturbation(0.1, perturbed_key="tau_plus_eps", executed_key="ran")
    keys = {t: make_oes_loss(_cfg(tmp_path, f"oes.target={t}"), actor, pert).tensor_keys.executed_action
            for t in ("executed", "perturbed")}
    assert keys == {"executed": ("next", "ran"), "perturbed": ("next", "tau_plus_eps")}
    with pytest.raises(ValueError, match="oes.target must be"):
        validate_oes_config(_cfg(tmp_path, "oes.target=clipped"))


def test_feedback_baseline_reaches_the_loss_and_may_change_on_resume(tmp_path):
    from omegaconf import OmegaConf

    from torchrl_oes import online_es
    from torchrl_oes.modules import make_flow_actor
    from torchrl_oes.online_es import STATE_FORMAT, make_oes_loss
    from torchrl_oes.sft import cache_key
    from torchrl_oes.transforms import TrajectoryPerturbation

    actor, pert = make_flow_actor(obs_dim=3, action_dim=2, chunk_size=4), TrajectoryPerturbation(0.1)
    assert make_oes_loss(_cfg(tmp_path), actor, pert).baseline is None  # the paper's J by default
    assert make_oes_loss(_cfg(tmp_path, "oes.feedback_baseline=mean"), actor, pert).baseline == "mean"
    old = _cfg(tmp_path)
    state = {"format": STATE_FORMAT, "config": OmegaConf.to_container(old, resolve=True),
             "sft_cache_key": cache_key(old.sft)}
    centered = _cfg(tmp_path, "oes.feedback_baseline=mean")
    assert online_es.resume_mismatches(state, centered) == []  # a second stage may center J
    del state["config"]["oes"]["feedback_baseline"]  # a state saved before the setting existed
    assert online_es.resume_mismatches(state, old) == []
    assert online_es.resume_mismatches(state, _cfg(tmp_path, "oes.feedback=success_only"))  # the method may not


def test_fill_postfix_shows_what_the_next_update_waits_for():
    from torchrl_oes.online_es import _fill_postfix

    status = {"num_successes": 350, "num_failures": 120, "num_incomplete": 2,
              "needed_successes": 320, "needed_failures": 80}
    post = _fill_postfix(status, 3, 700, 455)
    assert post == {"next": 3, "S": "320/320", "F": "80/80", "eps": 700, "online": "0.650"}
    status.update(num_successes=12, num_failures=3, needed_successes=397)
    post = _fill_postfix(status, 1, 0, 0)  # no episode yet: no division by zero
    assert (post["S"], post["F"], post["online"]) == ("12/397", "3/80", "0.000")


def test_mirrored_pairs_are_counted_with_their_discordance():
    from tensordict import TensorDict

    from torchrl_oes.online_es import _count_pairs

    # 4 env rows = 2 pairs, 3 time steps: pair 0 ends at t=1 (S, F: discordant) and t=2 (S, S);
    # pair 1 ends at t=2 (F, F)
    done = torch.tensor([[0, 1, 1], [0, 1, 1], [0, 0, 1], [0, 0, 1]], dtype=torch.bool)
    success = torch.tensor([[0, 1, 1], [0, 0, 1], [0, 0, 0], [0, 0, 0]], dtype=torch.bool)
    batch = TensorDict({"next": {"done": done[..., None], "success": success[..., None]}}, batch_size=[4, 3])
    assert _count_pairs(batch, ("next", "success"), 0, 0) == (3, 1)
    assert _count_pairs(batch, ("next", "success"), 10, 2) == (13, 3)  # accumulates
    batch["next", "done"][1, 1] = False  # a pair out of lock step is an error, not a count
    with pytest.raises(RuntimeError, match="lock step"):
        _count_pairs(batch, ("next", "success"), 0, 0)


def _record_batches(monkeypatch, *keys, alter=None):
    """Every batch the run's collector hands over, as copies of ``keys`` taken before the run reads it
    (after ``alter(batch)``, which may change it in place, when given)."""
    import torchrl.collectors

    batches = []

    class Recording(torchrl.collectors.Collector):
        def __iter__(self):
            for batch in super().__iter__():
                if alter is not None:
                    alter(batch)
                batches.append(batch.select(*keys).clone())
                yield batch

    monkeypatch.setattr(torchrl.collectors, "Collector", Recording)  # run_online_es imports it per call
    return batches


def test_mirrored_run_reports_pair_agreement(tmp_path, sft_cache, monkeypatch):
    done_key, success_key = ("next", "done"), ("next", "success_once")  # mirrored: J of the first success
    set_pairs = []  # the real outcomes of a pair's two episodes often agree: the first pair to finish is
    # made to disagree and the second to agree (the first's second episode takes the opposite outcome,
    # the second's the same), so that both counts are exercised; the later ones are left as they ran

    def set_outcomes(batch):
        done, success = batch[done_key], batch[success_key]  # [2 envs, T, 1], changed in place
        for t in done[0, :, 0].nonzero().flatten().tolist():
            if len(set_pairs) < 2:
                success[1, t] = ~success[0, t] if not set_pairs else success[0, t]
                set_pairs.append(t)

    batches = _record_batches(monkeypatch, done_key, success_key, alter=set_outcomes)
    cfg = _cfg(
        tmp_path, "oes.mirrored=true", "env.num_envs=2", "oes.num_updates=1", "oes.omega_size=2",
        "oes.success_fraction=1.0", "oes.max_episodes_without_fill=20", "eval.every=0",
        "eval.final_episodes=0", "logger.backend=none", cache=sft_cache,
    )
    summary = run_online_es(cfg, run_dir=tmp_path / "run")
    assert summary["updates"] == 1
    # the saved policy draws its own latents per env: the run's pairing is not part of it
    from torchrl_oes.modules import FlowMatchingActor

    assert FlowMatchingActor.load_checkpoint(summary["checkpoint"]).mirror_noise is False
    # the pairs, read off the collected episodes: env rows 2i and 2i + 1 end at the same step, and
    # the pair is discordant when one of them succeeded and the other did not
    pairs = discordant = chunks = 0
    counted = {}  # chunks collected after each batch -> (pairs, discordant) so far
    for batch in batches:
        done = batch[done_key].reshape(batch.shape[0], -1)
        success = batch[success_key].reshape(batch.shape[0], -1)
        assert batch.shape[0] == 2
        for t in range(done.shape[1]):
            assert bool(done[0, t]) == bool(done[1, t]), "a mirrored pair ended at different steps"
            if done[0, t]:
                pairs += 1
                discordant += int(bool(success[0, t]) != bool(success[1, t]))
        chunks += batch.numel()
        counted[chunks] = (pairs, discordant)
    assert chunks == summary["chunks"] and len(set_pairs) == 2 and 1 <= discordant < pairs
    assert (summary["pairs"], summary["discordant_pairs"]) == (pairs, discordant)
    assert 2 * summary["pairs"] == summary["episodes"]  # every finished episode belongs to a pair
    for row in summary["train_stats"]:  # the counts at the batch of each update
        assert (row["pairs"], row["discordant_pairs"]) == counted[row["chunks"]]


def test_a_fresh_run_into_a_used_run_dir_is_refused_unless_it_overwrites(tmp_path, sft_cache):
    cfg = _cfg(tmp_path, "oes.num_updates=1", *QUIET_RUN, cache=sft_cache)
    first = run_online_es(cfg, run_dir=tmp_path / "run")
    assert first["updates"] == 1
    # a second fresh run in the same run_dir is refused before any work, the first run's files untouched
    before = {f.name: f.read_bytes() for f in (tmp_path / "run").iterdir() if f.is_file()}
    with pytest.raises(FileExistsError, match="already holds a run"):
        run_online_es(cfg, run_dir=tmp_path / "run")
    assert {f.name: f.read_bytes() for f in (tmp_path / "run").iterdir() if f.is_file()} == before
    # overwrite=True (the benchmarks' reruns): the old run's state and summary go, a new run is made
    (tmp_path / "run" / "summary.json").write_text("{}")
    again = run_online_es(cfg, run_dir=tmp_path / "run", overwrite=True)
    assert again["updates"] == 1 and json.loads((tmp_path / "run" / "summary.json").read_text())["updates"] == 1


def test_the_maniskill_example_trains_as_the_recipe_does(tmp_path, sft_cache):
    """examples/online_es_maniskill.py, the recipe's core loop in one page, on a saved policy: with
    the recipe's settings it makes the recipe's updates (the same episodes, the same weights), in a
    ParallelEnv worker as in the recipe's SerialEnv (env.parallel=false)."""
    from torchrl_oes.sft import load_or_train_sft

    _, path, _ = load_or_train_sft(_cfg(tmp_path, cache=sft_cache).sft)
    small = ["oes.num_updates=2", "oes.omega_size=1", "oes.success_fraction=1.0", "oes.max_episodes_without_fill=40",
             "env.num_envs=1"]
    summary = run_online_es(_cfg(tmp_path, f"base_checkpoint='{path}'", *small, "eval.every=0",
                                 "eval.final_episodes=0", "eval.baseline=false", "logger.backend=none",
                                 cache=sft_cache), run_dir=tmp_path / "recipe")
    example = load_script("examples/online_es_maniskill.py")
    out = example.main(["--checkpoint", str(path), "--updates", "2", "--omega", "1", "--success-fraction", "1.0",
                        "--max-episodes-without-fill", "40", "--num-envs", "1",  # its ParallelEnv default
                        "--max-episode-steps", "90", "--eval-episodes", "2", "--sim-backend", "cpu",
                        "--out", str(tmp_path / "example.pt")])
    assert out["updates"] == 2 and out["before"].num_episodes == out["after"].num_episodes == 2
    for ours, theirs in zip(out["stats"], summary["train_stats"], strict=True):
        assert (ours["judged_episodes"], ours["judged_successes"]) == (theirs["judged_episodes"], theirs["judged_successes"])
        assert ours["loss_oes"] == pytest.approx(theirs["loss_oes"], rel=1e-6)
    recipe_weights = torch.load(summary["checkpoint"], weights_only=True)["state_dict"]
    example_weights = torch.load(tmp_path / "example.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(recipe_weights[k], example_weights[k]) for k in recipe_weights)
    base = torch.load(path, weights_only=True)["state_dict"]
    assert any(not torch.equal(base[k], example_weights[k]) for k in base)  # and they did move


def test_the_pullcube_pool_experiment_is_the_measured_command():
    # +experiment=pullcube_pool must stay the command line its README results were measured with
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        preset = compose(config_name="oes_maniskill", overrides=["+experiment=pullcube_pool"])
        measured = compose(config_name="oes_maniskill", overrides=[
            "sft.env.env_id=PullCube-v1", "env.scenes.mode=pool", "oes.omega_size=2500",
            "oes.max_episodes_without_fill=12000", "eval.every=0", "env.parallel=false", "oes.step_check.z=null",
            "eval.clip_actions=true", "eval.baseline=false", "oes.num_updates=2", "oes.sigma_end=0.01",
            "oes.anneal_updates=1", "oes.actor_checkpoints=[1]", "oes.max_staleness=0"])
    assert OmegaConf.to_container(preset) == OmegaConf.to_container(measured)
    assert preset.sft.env.env_id == "PullCube-v1" and preset.oes.sigma == 0.02 and preset.oes.lr == 1e-4
    validate_oes_config(preset)


def test_staleness_benchmark_runs_each_rule_and_counts_the_omega_make_up(tmp_path, sft_cache):
    bench = load_script("benchmarks/staleness_rules.py")
    result = bench.main([
        "--updates", "3", "--num-envs", "2", "--out", str(tmp_path / "out"), "--oes",
        *sft_overrides(sft_cache, prefix="sft.", size=RUN_SFT, max_episode_steps=90),
        "oes.omega_size=1", "oes.success_fraction=1.0",
        "oes.max_episodes_without_fill=60",
    ])
    rules = {r["rule"]: r for r in result["results"]}
    assert list(rules) == ["default", "strict", "in_flight"]
    assert (rules["default"]["max_staleness"], rules["default"]["in_flight_only"]) == (1, False)
    assert (rules["strict"]["max_staleness"], rules["strict"]["in_flight_only"]) == (0, False)
    assert (rules["in_flight"]["max_staleness"], rules["in_flight"]["in_flight_only"]) == (1, True)
    for r in rules.values():
        assert r["updates"] == 3 and len(r["omegas"]) == 3 and r["omega_size"] == 1
        assert r["episodes"] >= 3 and r["episodes_per_update"] == pytest.approx(r["episodes"] / 3)
    # the rules' contracts, read off what each Omega held (2 envs: an episode can be in flight
    # across an update): in_flight_only reaches the recipe's sampler, every Omega's trajectories
    # finished under the policy being updated, in flight across at most one update (max_staleness=1)
    assert all(o["started_older"] == 0 for o in rules["strict"]["omegas"])
    flight = rules["in_flight"]["omegas"]
    assert [o["version"] for o in flight] == [0, 1, 2]
    assert all(o["ended_older"] == 0 and o["oldest"] >= o["version"] - 1 for o in flight)
    assert rules["strict"]["drift_mean"] < 1e-4  # every chunk is the current policy's
    assert "in flight" in result["table"] and Path(result["plot"]).is_file()
    assert (tmp_path / "out" / "results.json").is_file()


def test_the_recipe_refuses_a_resume_without_a_run_dir(tmp_path):
    # Hydra gives every launch a new output folder: oes.resume=auto would silently start afresh
    import os
    import subprocess
    import sys

    cmd = [sys.executable, str(ROOT / "recipes" / "oes_maniskill.py"), "oes.resume=auto",
           f"hydra.run.dir={tmp_path / 'hydra'}", f"sft.demos.cache_dir={tmp_path / 'demos'}"]
    bad = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert bad.returncode != 0 and "oes.resume=auto needs run_dir=" in bad.stderr
    assert not (tmp_path / "demos").exists()  # before any work


def test_a_failed_setup_closes_the_rollout_env_and_collector(tmp_path, sft_cache, monkeypatch):
    # the first evaluation fails after the collector exists: the run shuts both down before it raises
    import weakref

    import torchrl.collectors
    from torchrl.collectors import Collector

    from torchrl_oes import evaluation, online_es

    made, collectors = [], []  # (weak references: nothing here keeps a collector alive)
    make_oes_env = online_es.make_oes_env

    def recording_env(cfg, actor):
        env, perturbation = make_oes_env(cfg, actor)
        made.append(weakref.ref(env))
        return env, perturbation

    class RecordingCollector(Collector):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            collectors.append(weakref.ref(self))

    def broken(*args, **kwargs):
        raise RuntimeError("evaluation broke")

    monkeypatch.setattr(online_es, "make_oes_env", recording_env)
    monkeypatch.setattr(torchrl.collectors, "Collector", RecordingCollector)  # run_online_es imports it per call
    monkeypatch.setattr(evaluation, "evaluate_policy", broken)
    cfg = _cfg(tmp_path, *QUIET_RUN, "eval.every=1", "eval.episodes=1", cache=sft_cache)
    try:
        run_online_es(cfg, run_dir=tmp_path / "run")
    except RuntimeError as err:
        # checked while the traceback still holds the run's frame (as a debugger or a logging
        # handler would): closed by the run itself, not by the collector's __del__ later
        assert "evaluation broke" in str(err)
        assert len(made) == len(collectors) == 1
        assert made[0]().is_closed and collectors[0]().closed
    else:
        pytest.fail("the broken evaluation did not raise")


def test_keep_best_file_never_gets_ahead_of_the_saved_state(tmp_path, sft_cache, monkeypatch):
    # A best found after the last state save goes to disk with the next save: a run that stops in
    # between leaves the file its state describes, so a resume keeps (and reports) the right policy.
    from torchrl_oes.modules import FlowMatchingActor
    from torchrl_oes.objectives.online_es import OnlineESLoss
    from torchrl_oes.online_es import BEST_ACTOR_FILE, STATE_FILE

    run = tmp_path / "run"
    keep = ("oes.keep_best=true", *QUIET_RUN)
    first = run_online_es(_cfg(tmp_path, "oes.num_updates=1", *keep, cache=sft_cache), run_dir=run)
    state = torch.load(run / STATE_FILE, weights_only=True)
    assert state["best"]["update"] == 0
    # any judged policy now beats the recorded best: the resumed run's first Omega finds a new one
    state["best"]["online_success"] = -1.0
    torch.save(state, run / STATE_FILE)

    def crash(self, tensordict):
        raise RuntimeError("stopped before the update")

    monkeypatch.setattr(OnlineESLoss, "forward", crash)
    with pytest.raises(RuntimeError, match="stopped before the update"):
        run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.resume=true", "oes.checkpoint_every=2", *keep,
                           cache=sft_cache), run_dir=run)
    saved = FlowMatchingActor.load_checkpoint(run / BEST_ACTOR_FILE)
    assert saved.checkpoint_extra["oes_updates"] == 0 == torch.load(run / STATE_FILE, weights_only=True)["best"]["update"]
    sft = torch.load(first["sft_checkpoint"], weights_only=False)["state_dict"]
    assert all(torch.equal(v, sft[k]) for k, v in saved.state_dict().items())  # the policy before any update


def test_judge_window_cohort_leaves_out_the_episodes_in_flight_at_an_update(tmp_path, sft_cache):
    # 2 envs and |Omega| = 1: at every update the other env's episode is in flight. Each update's
    # finished episodes split into those judged (the cohort begun after the last weight change)
    # and those left out; with rule=finished none is left out.
    for rule in ("finished", "cohort"):
        summary = run_online_es(_cfg(tmp_path, *QUIET_RUN, "env.num_envs=2", "oes.num_updates=3",
                                     f"oes.judge_window={rule}", cache=sft_cache), run_dir=tmp_path / rule)
        rows = summary["train_stats"]
        assert len(rows) == 3 and all(r["judged_episodes"] >= 1 for r in rows)
        episodes = [0] + [r["episodes"] for r in rows]
        left_out = [0] + [r["judge_left_out"] for r in rows]
        for i, row in enumerate(rows, start=1):
            assert episodes[i] - episodes[i - 1] == row["judged_episodes"] + left_out[i] - left_out[i - 1]
        assert (left_out[-1] > 0) == (rule == "cohort")
        # at most one Omega per collector batch (the chunk budget's last update relies on it)
        chunks = [r["chunks"] for r in rows]
        assert chunks == sorted(set(chunks))


def test_eval_every_chunks_spaces_the_curve_in_collected_chunks(tmp_path, sft_cache):
    # a point after each update at which the chunks collected crossed another multiple of K,
    # none after the others (PPO's and GRPO's schedule: benchmarks/compare.py spaces all three so)
    K = 40
    summary = run_online_es(_cfg(tmp_path, *QUIET_RUN, "oes.num_updates=5", "eval.every=0", f"eval.every_chunks={K}",
                                 "eval.episodes=1", "eval.final_episodes=1", "eval.baseline=false",
                                 cache=sft_cache), run_dir=tmp_path / "run")
    chunks = [0] + [r["chunks"] for r in summary["train_stats"]]  # collected by each update
    due, last = [0], 0
    for u in range(1, len(chunks) - 1):  # the last update's point is the final evaluation
        if chunks[u] // K > last // K:
            due.append(u)
            last = chunks[u]
    assert [p["update"] for p in summary["curve"]] == due + [len(chunks) - 1]
    assert len(due) >= 2 and len(due) < len(chunks) - 1  # some updates are points, not all


def test_a_state_saved_before_the_judge_window_resumes_with_its_unjudged_episodes(tmp_path, sft_cache):
    from torchrl_oes import online_es

    run = tmp_path / "run"
    first = run_online_es(_cfg(tmp_path, "oes.num_updates=1", *QUIET_RUN, cache=sft_cache), run_dir=run)
    state = torch.load(run / online_es.STATE_FILE, weights_only=False)
    assert state["judge_window"]["rule"] == "finished"
    # the old format: the judged totals in the counters, 3 episodes (1 success) not yet judged
    del state["judge_window"]
    state["counters"].update(judged_episodes=first["episodes"] - 3, judged_successes=state["counters"]["online_successes"] - 1)
    torch.save(state, run / online_es.STATE_FILE)
    second = run_online_es(_cfg(tmp_path, "oes.num_updates=2", "oes.resume=true", *QUIET_RUN, cache=sft_cache), run_dir=run)
    row = second["train_stats"][-1]
    # every episode finished after the resume is judged, with the 3 carried over
    assert row["judged_episodes"] == 3 + row["episodes"] - first["episodes"]
    assert row["judged_successes"] >= 1 and row["judge_left_out"] == 0


def test_a_curve_point_lost_to_a_stop_during_its_evaluation_is_taken_on_resume(tmp_path, sft_cache):
    from torchrl_oes.online_es import STATE_FILE

    run = tmp_path / "run"
    first = run_online_es(_cfg(tmp_path, "oes.num_updates=2", *RESUME_RUN, cache=sft_cache), run_dir=run)
    assert [p["update"] for p in first["curve"]] == [0, 1, 2]
    # as if the run had stopped during update 2's point: saved before it, without it
    state = torch.load(run / STATE_FILE, weights_only=True)
    state["curve"] = state["curve"][:-1]
    torch.save(state, run / STATE_FILE)
    second = run_online_es(_cfg(tmp_path, "oes.num_updates=3", "oes.resume=true", *RESUME_RUN,
                                cache=sft_cache), run_dir=run)
    assert [p["update"] for p in second["curve"]] == [0, 1, 2, 3]
    assert second["curve"][2]["chunks"] == first["chunks"]  # taken before any new collection


def test_a_resumed_run_does_not_inherit_the_kept_best_same_as_last(tmp_path, sft_cache):
    from torchrl_oes.online_es import STATE_FILE

    run = tmp_path / "run"
    first = run_online_es(_cfg(tmp_path, *QUIET_RUN, "oes.num_updates=1", "oes.keep_best=true",
                               cache=sft_cache), run_dir=run)
    assert first["best"] is not None
    # the saved run had found its kept policy the same as its last one
    state = torch.load(run / STATE_FILE, weights_only=True)
    state["best"]["same_as_last"] = True
    torch.save(state, run / STATE_FILE)
    # resumed without a final evaluation (nothing compares them again): the flag is not carried over
    again = run_online_es(_cfg(tmp_path, *QUIET_RUN, "oes.num_updates=1", "oes.keep_best=true", "oes.resume=true",
                               cache=sft_cache), run_dir=run)
    assert "same_as_last" not in again["best"]
    assert "the same weights as the last policy" not in again["table"]


@pytest.fixture(scope="module")
def quiet_chunks(sft_cache, tmp_path_factory):
    """A QUIET_RUN of 3 updates: the chunks collected by each update, and the collector's batch size.

    The chunk budgets below are read off it: a run of these settings (same seeds; evaluations draw on
    RNGs of their own) makes the same updates at the same chunk counts, whatever the SFT policy is.
    """
    tmp = tmp_path_factory.mktemp("quiet_chunks")
    with pytest.MonkeyPatch.context() as mp:
        batches = _record_batches(mp, ("next", "done"))
        summary = run_online_es(_cfg(tmp, "oes.num_updates=3", *QUIET_RUN, cache=sft_cache), run_dir=tmp / "run")
    sizes = {b.numel() for b in batches}
    assert summary["updates"] == 3 and len(sizes) == 1
    return [r["chunks"] for r in summary["train_stats"]], sizes.pop()


def test_eval_time_counts_every_evaluation_and_the_budget_end_saves_the_state(tmp_path, sft_cache, monkeypatch,
                                                                             quiet_chunks):
    import torchrl_oes.evaluation as evaluation
    from torchrl_oes.online_es import STATE_FILE

    clock = _clock_per_update(monkeypatch, 1.0)  # each update takes 1 s; each evaluation 100 s more
    real = evaluation.evaluate_policy
    state_at_eval = []  # the saved updates when each evaluation starts

    def slow(*args, **kwargs):
        path = tmp_path / "run" / STATE_FILE
        state_at_eval.append(torch.load(path, weights_only=True)["updates"] if path.is_file() else None)
        clock.advance(100.0)
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluation, "evaluate_policy", slow)
    # the chunk budget ends the run in the batch of its second update, not at a multiple of
    # oes.checkpoint_every=4; a point of the curve after update 1 is evaluated during training
    # (update 0's and the final baseline and adapted evaluations before and after it)
    chunks, _ = quiet_chunks
    summary = run_online_es(_cfg(tmp_path, *QUIET_RUN, "oes.num_updates=50", f"oes.max_chunks={chunks[1]}",
                                 "oes.checkpoint_every=4", "eval.every=1", "eval.episodes=1", "eval.final_episodes=1",
                                 "eval.reuse_baseline=false", cache=sft_cache), run_dir=tmp_path / "run")
    assert summary["updates"] == 2 and [p["update"] for p in summary["curve"]] == [0, 1, 2]
    assert len(state_at_eval) == 6  # adapted and baseline at each of the 3 points
    # every evaluation is evaluation time, wherever it ran; none of it is training time
    assert summary["time"]["eval_s"] == 6 * 100.0
    assert summary["time"]["train_s"] == 2 * 1.0
    assert [p["train_s"] for p in summary["curve"]] == [0.0, 1.0, 2.0]
    # the final evaluations start from a state saved at the run's last update (a kill there loses nothing)
    assert state_at_eval[-2:] == [summary["updates"]] * 2


def test_the_final_evaluation_replaces_a_smaller_point_of_the_same_weights_only():
    from torchrl_oes.online_es import add_final_point

    def res(n, rate):
        return {"num_episodes": n, "success_once": rate}

    final = {"adapted": res(8, 0.75)}
    where = {"update": 3, "chunks": 90, "episodes": 9, "train_s": 1.0, "weights_version": 5}
    # the same weights (update 3, version 5) with a smaller point: the final evaluation replaces it
    curve = [{"update": 0, "weights_version": 0, "adapted": res(2, 0.5)},
             {"update": 3, "chunks": 60, "weights_version": 5, "adapted": res(2, 1.0)}]
    add_final_point(curve, final, where)
    assert len(curve) == 2 and curve[-1]["adapted"] == res(8, 0.75) and curve[-1]["chunks"] == 60
    # a point of as many episodes stays
    add_final_point(curve, {"adapted": res(8, 0.25)}, where)
    assert curve[-1]["adapted"] == res(8, 0.75)
    # the last step was rejected after its point (same update, version 6): a second point
    add_final_point(curve, {"adapted": res(8, 0.5)}, {**where, "weights_version": 6})
    assert [(p["update"], p["weights_version"], p["adapted"]["success_once"]) for p in curve] == \
        [(0, 0, 0.5), (3, 5, 0.75), (3, 6, 0.5)]
    # a later update: a new point; an older state's point without a version counts as the same weights
    add_final_point(curve, final, {**where, "update": 4, "weights_version": 7})
    old = [{"update": 4, "adapted": res(1, 0.0)}]
    add_final_point(old, final, {**where, "update": 4})
    assert len(curve) == 4 and old == [{"update": 4, "adapted": res(8, 0.75)}]


def test_the_chunk_budgets_last_update_is_the_final_evaluations_point(tmp_path, sft_cache, monkeypatch, quiet_chunks):
    # the update that reaches oes.max_chunks ends the run: its point of the curve is the final
    # evaluation (eval.final_episodes), not an eval.episodes one run just before it
    from torchrl_oes import evaluation

    evaluated = record_returns(monkeypatch, evaluation, "evaluate_policy")  # run_online_es imports it per call
    chunks, batch = quiet_chunks
    budget = chunks[1]  # update 2 comes in the batch that reaches it
    eval_args = ("oes.num_updates=50", "eval.every=0", "eval.episodes=1", "eval.final_episodes=2",
                 "eval.baseline=false")
    # eval.every_chunks=budget: update 2 is the first whose point is due
    summary = run_online_es(_cfg(tmp_path, *QUIET_RUN, *eval_args, f"oes.max_chunks={budget}",
                                 f"eval.every_chunks={budget}", cache=sft_cache), run_dir=tmp_path / "run")
    curve = summary["curve"]
    assert summary["updates"] == 2 and summary["train_stats"][-1]["chunks"] == summary["chunks"] == budget
    assert [p["update"] for p in curve] == [0, 2]
    assert [p["adapted"]["num_episodes"] for p in curve] == [1, 2]
    assert [r.num_episodes for r in evaluated] == [1, 2]  # no 1-episode evaluation at update 2
    # the budget crossed in a later batch than the last update's: that update's point (due) is
    # evaluated, then the final evaluation replaces it. The first update with a batch of no update
    # after it: a budget of one chunk more than it had is crossed in that batch
    last = next((u for u in (2, 1) if chunks[u] - chunks[u - 1] > batch), None)
    assert last is not None, f"every update of {chunks} came in the batch after the last one ({batch} chunks)"
    budget = chunks[last - 1] + 1
    evaluated.clear()
    later = run_online_es(_cfg(tmp_path, *QUIET_RUN, *eval_args, f"oes.max_chunks={budget}",
                               f"eval.every_chunks={chunks[last - 1]}", cache=sft_cache), run_dir=tmp_path / "later")
    assert later["updates"] == last and later["train_stats"][-1]["chunks"] < budget <= later["chunks"]
    assert [p["update"] for p in later["curve"]] == [0, last]
    assert [r.num_episodes for r in evaluated] == [1, 1, 2]
    assert later["curve"][-1]["adapted"]["num_episodes"] == 2
    assert later["curve"][-1]["adapted"]["success_once"] == later["final"]["adapted"]["success_once"]


def test_a_resume_of_a_run_whose_chunk_budget_is_spent_collects_nothing_more(tmp_path, sft_cache):
    args = (*QUIET_RUN, "oes.num_updates=50", "oes.max_chunks=56", "eval.final_episodes=1", "logger.backend=csv")
    first = run_online_es(_cfg(tmp_path, *args, cache=sft_cache), run_dir=tmp_path / "run")
    again = run_online_es(_cfg(tmp_path, *args, "oes.resume=true", cache=sft_cache), run_dir=tmp_path / "run")
    assert (again["chunks"], again["episodes"], again["updates"]) == (first["chunks"], first["episodes"], first["updates"])
    # the final evaluation is the logger's last point of the curve (eval.every=0: its only one)
    logged = (tmp_path / "run" / "oes_maniskill" / "scalars" / "eval" / "success_once.csv").read_text().split()
    assert logged[0].split(",")[0] == str(first["updates"])


def test_adapted_checkpoints_carry_the_run_s_horizon_and_sim(tmp_path, sft_cache):
    from torchrl_oes.modules import FlowMatchingActor

    run_online_es(_cfg(tmp_path, *QUIET_RUN, "oes.num_updates=1", "env.max_episode_steps=80", cache=sft_cache),
                  run_dir=tmp_path / "run")
    extra = FlowMatchingActor.load_checkpoint(tmp_path / "run" / "oes_actor.pt").checkpoint_extra
    assert (extra["max_episode_steps"], extra["sim_backend"]) == (80, "cpu")  # not the SFT's 90


def test_keep_best_turned_off_at_a_resume_reports_no_kept_policy(tmp_path, sft_cache):
    args = (*QUIET_RUN, "eval.final_episodes=1")
    run_online_es(_cfg(tmp_path, *args, "oes.num_updates=1", "oes.keep_best=true", cache=sft_cache),
                  run_dir=tmp_path / "run")
    later = run_online_es(_cfg(tmp_path, *args, "oes.num_updates=2", "oes.keep_best=false", "oes.resume=true",
                               cache=sft_cache), run_dir=tmp_path / "run")
    assert later["updates"] == 2 and later.get("best") is None and "kept" not in later["final"]
