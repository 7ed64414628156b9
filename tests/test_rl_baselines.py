"""The RL baselines: FlowSDEActor's chain log-prob, PPO / GRPO pieces, and both recipes end to end."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from _scripts import CONFIG_DIR, fake_clock, load_script, recipe_cfg, record_returns, sft_overrides
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Normal
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_oes.envs.scenes import SceneScheduler
from torchrl_oes.modules import (
    FlowChainDistribution,
    FlowMatchingActor,
    FlowSDEActor,
    make_flow_actor,
)
from torchrl_oes.rl import (
    clipped_policy_epochs,
    episode_returns,
    group_ids_for_rollout,
    group_normalized_advantages,
    group_scene_config,
    make_critic,
    make_train_env,
    valid_steps,
)

def _recipe(name: str):
    return load_script(f"recipes/{name}.py")


def _actor(integrator="euler", num_steps=5, **kwargs):
    torch.manual_seed(0)
    flow = make_flow_actor(3, 2, 4, hidden=16, depth=1, num_steps=num_steps,
                           integrator=integrator, obs_loc=0.5, obs_scale=2.0)
    return FlowSDEActor(flow, **kwargs)


def _batch(n=6, key="observation"):
    return TensorDict({key: torch.randn(n, 3)}, batch_size=[n])


# --------------------------------------------------------------------------------------------- #
# FlowSDEActor: the chain and its log-prob
# --------------------------------------------------------------------------------------------- #
@pytest.mark.parametrize("integrator", ["euler", "midpoint"])
@pytest.mark.parametrize("include_prior", [False, True])
def test_chain_log_prob_matches_a_direct_gaussian_computation(integrator, include_prior):
    sigma = [0.3, 0.2, 0.1, 0.05, 0.02]
    sde = _actor(integrator, sigma=sigma, include_prior=include_prior)
    with torch.no_grad():
        td = sde(_batch())
    chain = td["flow_chain"]
    assert chain.shape == (6, 6, 4, 2) and td["action_log_prob"].shape == (6,)
    assert torch.equal(chain[:, 0], td["flow_noise"]) and torch.equal(chain[:, -1], td["action"])
    # direct: each transition is N(A_k + dt * v(A_k, t_k, o), sigma_k^2 I)  (Euler) or the
    # midpoint step's mean; summed over the chain with torch.distributions.Normal
    flow, dt = sde.flow, 1.0 / 5
    feat = (td["observation"] - 0.5) / 2.0
    v = flow.action_expert
    expected = torch.zeros(6)
    for k in range(5):
        a, t = chain[:, k], torch.full((6,), k * dt)
        if integrator == "euler":
            mean = a + dt * v(a, t, feat)
        else:
            mean = a + dt * v(a + 0.5 * dt * v(a, t, feat), t + 0.5 * dt, feat)
        expected += Normal(mean, sigma[k]).log_prob(chain[:, k + 1]).sum((-2, -1)).detach()
    if include_prior:
        expected += Normal(0.0, 1.0).log_prob(chain[:, 0]).sum((-2, -1))
    torch.testing.assert_close(td["action_log_prob"], expected, rtol=1e-5, atol=1e-3)
    dist = sde.get_dist(td)
    assert isinstance(dist, FlowChainDistribution)
    torch.testing.assert_close(dist.log_prob(chain), expected, rtol=1e-5, atol=1e-3)
    # the closed-form entropy is the sum of the transitions' Gaussian entropies
    ent = sum(Normal(0.0, s).entropy() * 8 for s in sigma) + (
        Normal(0.0, 1.0).entropy() * 8 if include_prior else 0.0)
    torch.testing.assert_close(dist.entropy(), torch.full((6,), float(ent)))


def test_log_prob_is_bit_identical_when_recomputed_on_the_same_batch():
    sde = _actor(sigma=0.05)
    with torch.no_grad():
        td = sde(_batch(8))
    lp = sde.log_prob(td)  # with gradients, as a loss computes it
    assert lp.requires_grad and torch.equal(lp.detach(), td["action_log_prob"])


def test_deterministic_exploration_gives_the_ode_chunk_and_same_weights():
    sde = _actor(sigma=0.1)
    assert {id(p) for p in sde.flow.parameters()} == {id(p) for p in sde.parameters()}
    obs = _batch()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        ode = sde.flow(obs.clone())["action"]
        chunk = sde(obs.clone())["action"]
    assert torch.equal(ode, chunk)
    # random exploration: the chunk is the ODE's of the same z plus noise of about sigma's size
    with torch.no_grad():
        td = sde(obs.clone())
        gap = (td["action"] - sde.flow.regenerate(td)).pow(2).mean().sqrt()
    assert 0.01 < float(gap) < 0.5


def test_learned_sigma_gets_gradients_through_ppo_entropy():
    sde = _actor(sigma=0.1, learn_sigma=True)
    with torch.no_grad():
        td = sde(_batch())
    td["advantage"] = torch.randn(6, 1)
    loss = ClipPPOLoss(sde, None, entropy_bonus=True, entropy_coeff=0.01)
    out = loss(td)
    per_dim = math.log(0.1) + 0.5 * math.log(2 * math.pi * math.e)
    assert float(out["entropy"]) == pytest.approx(5 * 8 * per_dim, rel=1e-5)  # K=5, H*A=8
    (out["loss_objective"] + out["loss_entropy"]).backward()
    assert sde.log_sigma.grad is not None and sde.log_sigma.grad.abs().sum() > 0


def test_nested_keys():
    torch.manual_seed(0)
    flow = make_flow_actor(3, 2, 4, hidden=16, depth=1, num_steps=3, in_keys=[("agent", "obs")],
                           action_key=("agent", "action"), noise_key=("agent", "z"))
    sde = FlowSDEActor(flow, chain_key=("agent", "chain"), log_prob_key=("agent", "action_log_prob"))
    with torch.no_grad():
        td = sde(TensorDict({"agent": {"obs": torch.randn(5, 3)}}, batch_size=[5]))
    assert td["agent", "chain"].shape == (5, 4, 4, 2)
    loss = ClipPPOLoss(sde, None)
    assert loss.tensor_keys.sample_log_prob == ("agent", "action_log_prob")
    assert loss.tensor_keys.action == ("agent", "chain")
    td["advantage"] = torch.randn(5, 1)
    assert float(loss(td)["mean_ratio"]) == 1.0


def test_bad_inputs():
    flow = make_flow_actor(3, 2, 4, hidden=16, depth=1, num_steps=3)
    with pytest.raises(ValueError, match="sigma must be one value or num_steps=3"):
        FlowSDEActor(flow, sigma=[0.1, 0.2])
    with pytest.raises(ValueError, match="positive"):
        FlowSDEActor(flow, sigma=0.0)
    with pytest.raises(TypeError, match="wraps a FlowMatchingActor"):
        FlowSDEActor(nn.Linear(2, 2))
    sde = FlowSDEActor(flow)
    with pytest.raises(KeyError, match="flow_chain"):
        sde.get_dist(_batch())
    with torch.no_grad():
        td = sde(_batch())
    other = td["flow_chain"].clone()
    other[:, 1] += 1.0
    with pytest.raises(ValueError, match="another chain"):
        sde.get_dist(td).log_prob(other)
    td["flow_chain"] = td["flow_chain"][:, :-1]
    with pytest.raises(ValueError, match="num_steps \\+ 1"):
        sde.get_dist(td)


# --------------------------------------------------------------------------------------------- #
# PPO pieces: the ratio on fresh data, GAE on truncation vs termination
# --------------------------------------------------------------------------------------------- #
def test_ppo_ratio_is_one_on_the_first_epoch_over_fresh_data():
    sde = _actor(sigma=0.05)
    critic = make_critic(sde.flow, hidden=16, depth=1)
    with torch.no_grad():
        data = sde(_batch(32))
    data["advantage"] = torch.randn(32, 1)
    data["value_target"] = torch.randn(32, 1)
    loss = ClipPPOLoss(sde, critic, clip_epsilon=0.2)
    out = loss(data)
    # the whole fresh batch: the recomputed log-prob is the stored one, bit for bit
    assert float(out["mean_ratio"]) == 1.0 and float(out["max_ratio"]) == 1.0
    assert float(out["kl_approx"]) == 0.0 and float(out["clip_fraction"]) == 0.0
    # a minibatch of it: other matmul shapes, the same ratio up to float rounding
    sub = loss(data[torch.randperm(32)[:7]])
    assert abs(float(sub["mean_ratio"]) - 1.0) < 1e-4
    # the ratio moves once the weights do
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    optim.zero_grad()
    (out["loss_objective"] + out["loss_critic"]).backward()
    assert all(p.grad is not None for p in critic.parameters())
    optim.step()
    assert abs(float(loss(data)["mean_ratio"]) - 1.0) > 1e-3


def test_gae_bootstraps_on_truncation_but_not_on_termination():
    # two rows of 3 chunk steps; reward 0; V(o) = 1 everywhere; gamma = 0.5, lambda = 1
    value = TensorDictModule(lambda obs: torch.ones(*obs.shape[:-1], 1), in_keys=["observation"],
                             out_keys=["state_value"])
    gae = GAE(gamma=0.5, lmbda=1.0, value_network=value, average_gae=False)
    terminated = torch.zeros(2, 3, 1, dtype=torch.bool)
    truncated = torch.zeros(2, 3, 1, dtype=torch.bool)
    terminated[0, 1] = True  # row 0: success at step 1 (terminated), then a new episode
    truncated[1, 1] = True  # row 1: time limit at step 1 (truncated only), then a new episode
    data = TensorDict({
        "observation": torch.randn(2, 3, 4),
        "next": {"observation": torch.randn(2, 3, 4), "reward": torch.zeros(2, 3, 1),
                 "terminated": terminated, "truncated": truncated, "done": terminated | truncated},
    }, batch_size=[2, 3])
    gae(data)
    adv = data["advantage"].squeeze(-1)
    # terminated: A_1 = r - V = -1 (no bootstrap); A_0 = (r + 0.5 V(o_1) - V) + 0.5 A_1 = -0.5 - 0.5
    assert adv[0, 1].item() == pytest.approx(-1.0) and adv[0, 0].item() == pytest.approx(-1.0)
    # truncated: A_1 = r + 0.5 V(next o) - V = -0.5 (bootstrapped); A_0 = -0.5 - 0.25
    assert adv[1, 1].item() == pytest.approx(-0.5) and adv[1, 0].item() == pytest.approx(-0.75)
    # the next episode (step 2) is not mixed into either: the batch end is not done: bootstrap
    assert adv[0, 2].item() == pytest.approx(-0.5) and adv[1, 2].item() == pytest.approx(-0.5)


# --------------------------------------------------------------------------------------------- #
# GRPO pieces: group-normalized advantages, valid steps, scene groups
# --------------------------------------------------------------------------------------------- #
def test_grpo_advantages_are_zero_mean_unit_std_per_group():
    torch.manual_seed(0)
    groups = torch.tensor([0] * 8 + [3] * 5 + [7] * 4)
    returns = torch.rand(17)
    returns[13:] = 1.0  # group 7: all successes, no signal
    adv = group_normalized_advantages(returns, groups)
    for g in (0, 3):
        a = adv[groups == g]
        assert abs(float(a.mean())) < 1e-6
        assert float(a.std(unbiased=False)) == pytest.approx(1.0, abs=1e-4)
    assert torch.equal(adv[groups == 7], torch.zeros(4))
    binary = group_normalized_advantages(torch.tensor([1.0, 0.0, 0.0, 0.0]), torch.zeros(4))
    expected = torch.tensor([3.0, -1.0, -1.0, -1.0]) / math.sqrt(3)  # one success in four
    torch.testing.assert_close(binary, expected, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="must match"):
        group_normalized_advantages(torch.zeros(3), torch.zeros(4))


def test_valid_steps_and_episode_returns_drop_the_rollout_padding():
    done = torch.tensor([[0, 1, 1, 1], [0, 0, 0, 1]], dtype=torch.bool).unsqueeze(-1)
    reward = torch.tensor([[0.0, 1.0, 1.0, 1.0], [0.5, 0.0, 0.0, 0.0]]).unsqueeze(-1)
    data = TensorDict({"next": {"done": done, "reward": reward}}, batch_size=[2, 4])
    valid = valid_steps(data)
    assert valid.tolist() == [[True, True, False, False], [True, True, True, True]]
    assert episode_returns(data, valid).tolist() == [1.0, 0.5]


@pytest.mark.parametrize("num_rows, group_size", [(1, 4), (2, 4), (4, 2), (4, 4)])
def test_group_scenes_put_each_group_on_one_scene(num_rows, group_size):
    cfg = group_scene_config({"mode": "pool", "seed": 100, "num_scenes": 5}, group_size,
                             num_groups=0, seed=1)
    # one scheduler per CPU worker, as ManiSkillWrapper builds them (row offset i, stride N)
    workers = [SceneScheduler(cfg, 1, row_offset=i, row_stride=num_rows) for i in range(num_rows)]
    by_group: dict[int, set] = {}
    for reset in range(6 * group_size // num_rows):  # six groups
        seeds = [int(w.next(torch.tensor([0]))[1]) for w in workers]
        for g, s in zip(group_ids_for_rollout(num_rows, reset, group_size).tolist(), seeds):
            by_group.setdefault(g, set()).add(s)
    assert all(len(s) == 1 for s in by_group.values())
    visited = [next(iter(by_group[g])) for g in sorted(by_group)]
    assert set(visited[:5]) == set(range(100, 105))  # the whole pool, shuffled, then cycled
    fixed = group_scene_config({"mode": "fixed", "seed": 7}, 3, num_groups=0)
    assert fixed.pool == [7, 7, 7]
    fresh = group_scene_config({"mode": "random"}, 2, num_groups=3, seed=0)
    assert len(fresh.pool) == 6 and fresh.pool[0] == fresh.pool[1] != fresh.pool[2]


# --------------------------------------------------------------------------------------------- #
# the recipes end to end (ManiSkill CPU sim, tiny SFT shared by both)
# --------------------------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def caches(tmp_path_factory):
    return tmp_path_factory.mktemp("rl_caches")


def _cfg(name, caches, *overrides):
    return recipe_cfg(name, caches, "eval.every=1", "eval.episodes=1", "eval.final_episodes=2", *overrides)


def test_default_configs_compose():
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        ppo = compose(config_name="ppo_maniskill")
        grpo = compose(config_name="grpo_maniskill")
    _recipe("ppo_maniskill").validate_ppo_config(ppo)
    _recipe("grpo_maniskill").validate_grpo_config(grpo)
    assert ppo.env.reward_mode == grpo.env.reward_mode == "sparse"
    assert ppo.env.scenes.seed == ppo.sft.eval.fixed_scene_seed


@pytest.mark.parametrize(
    "name, override, match",
    [
        ("ppo_maniskill", "ppo.chunks_per_iteration=7", "multiple of env.num_envs"),
        ("ppo_maniskill", "env.reward_mode=shaped", "env.reward_mode must be"),
        ("ppo_maniskill", "sde.sigma=0", "sde.sigma must be > 0"),
        ("grpo_maniskill", "sde.sigma=inf", "sde.sigma must be > 0 and finite"),
        ("grpo_maniskill", "grpo.group_size=1", "group_size must be >= 2"),
        ("grpo_maniskill", "grpo.group_size=3", "must divide"),
        ("grpo_maniskill", "eval.policy=both", "eval.policy must be"),
        ("ppo_maniskill", "ppo.grad_clip=-1", "ppo.grad_clip must be null or > 0"),
        ("grpo_maniskill", "grpo.grad_clip=0", "grpo.grad_clip must be null or > 0"),
        ("ppo_maniskill", "sde.sigma=[0.1,0.1]", "one per denoising step"),
        ("ppo_maniskill", "sde.sigma_min=0.6", "0 < min < max"),
        ("ppo_maniskill", "sde.learn_sigma=true sde.sigma=0.6", "outside"),
        ("ppo_maniskill", "ppo.loss_critic_type=l3", "loss_critic_type"),
        ("ppo_maniskill", "ppo.critic_depth=0", "critic_depth"),
        ("ppo_maniskill", "eval.every_chunks=-5", "every_chunks"),
        ("grpo_maniskill", "eval.every_chunks=1.5", "eval.every_chunks must be null or an int >= 1"),
        ("ppo_maniskill", "eval.every=-1", "eval.every must be an int >= 0"),
        ("ppo_maniskill", "ppo.max_chunks=0", "max_chunks"),
        ("grpo_maniskill", "grpo.adv_eps=-1", "adv_eps"),
        ("ppo_maniskill", "ppo.target_kl=-0.01", "ppo.target_kl must be null or > 0"),
        ("grpo_maniskill", "grpo.target_kl=0", "grpo.target_kl must be null or > 0"),
        ("ppo_maniskill", "ppo.entropy_coeff=-0.1", "ppo.entropy_coeff must be >= 0"),
        ("ppo_maniskill", "ppo.critic_coeff=-1", "ppo.critic_coeff must be >= 0"),
        ("ppo_maniskill", "eval.num_envs=0", "eval.num_envs must be an int >= 1"),
        ("ppo_maniskill", "logger.backend=bogus", "logger.backend must be one of"),
        ("grpo_maniskill", "logger.backend=bogus", "logger.backend must be one of"),
        ("ppo_maniskill", "ppo.seed=-1", "ppo.seed must be an int >= 0"),
        ("grpo_maniskill", "eval.seed=-1", "eval.seed must be an int >= 0"),
        ("ppo_maniskill", "ppo.actor_lr=inf", "ppo.actor_lr must be a finite number > 0"),
        ("grpo_maniskill", "grpo.actor_lr=abc", "grpo.actor_lr must be a finite number > 0"),
        ("ppo_maniskill", "env.num_envs=2.5", "env.num_envs must be an int >= 1"),
        ("grpo_maniskill", "env.scenes.mode=pool env.scenes.order=bogus", "env.scenes: .*order"),
        ("grpo_maniskill", "eval.clip_actions=1", "eval.clip_actions must be true or false"),
    ],
)
def test_bad_config_fails_before_work(tmp_path, name, override, match):
    cfg = _cfg(name, tmp_path, "env.num_envs=2", *override.split())
    run = getattr(_recipe(name), "run_ppo" if name.startswith("ppo") else "run_grpo")
    with pytest.raises(ValueError, match=match):
        run(cfg, run_dir=tmp_path / "run")
    assert not (tmp_path / "demos").exists()


def _check_summary(summary, run, method):
    assert (run / "summary.json").is_file() and Path(summary["plot"]).is_file()
    assert json.loads((run / "summary.json").read_text())["method"] == method
    assert set(summary["final"]) == {"baseline", "adapted"}
    assert all(r["num_episodes"] == 2 for r in summary["final"].values())
    assert [p["update"] for p in summary["curve"]] == [0, 1, 2]
    # the last point is the final evaluation (2 episodes), not a 1-episode one run just before it
    assert [p["adapted"]["num_episodes"] for p in summary["curve"]] == [1, 1, 2]
    # the TorchRL logger has every point of the curve, the final one included, and the clocks
    scalars = run / f"{method.lower()}_maniskill" / "scalars"  # the configs' logger.exp_name
    for name in ("eval/success_once", "eval_baseline/success_once", "time/train_s", "time/eval_s"):
        steps = [line.split(",")[0] for line in (scalars / f"{name}.csv").read_text().split()]
        assert steps == [str(p["update"]) for p in summary["curve"]], name
    # training wall time along the curve: evaluations are not training, so it only grows
    train_s = [p["train_s"] for p in summary["curve"]]
    assert train_s == sorted(train_s) and train_s[-1] == pytest.approx(summary["time"]["train_s"])
    assert list(run.rglob("*.csv")), "the TorchRL CSV logger wrote nothing"
    # the fine-tuned actor is a FlowMatchingActor checkpoint that names its task and method config
    key = method.lower()
    assert Path(summary["checkpoint"]) == run / f"{key}_actor.pt"
    extra = FlowMatchingActor.load_checkpoint(summary["checkpoint"]).checkpoint_extra
    assert extra[f"{key}_iterations"] == len(summary["train_stats"]) == 2
    assert {"env_id", "control_mode", f"{key}_config", "sde_config", "sigma"} <= set(extra)
    assert "eval" not in extra  # the SFT's own evaluation is not passed on as the tuned policy's
    assert extra["env_id"] == summary["env_id"] and extra["sft_checkpoint"] == summary["sft_checkpoint"]


def test_ppo_recipe_runs(caches, tmp_path, monkeypatch):
    from torchrl_oes import rl

    # the run's clock stands still but for 1 s per iteration's epochs and 100 s per evaluation
    clock = fake_clock(monkeypatch, rl)
    evaluate, epochs, evaluations = rl.RunRecorder._evaluate, rl.clipped_policy_epochs, []

    def slow_evaluate(self, *args, **kwargs):
        evaluations.append(args)
        clock.advance(100.0)
        return evaluate(self, *args, **kwargs)

    def timed_epochs(*args, **kwargs):  # run_ppo imports it per call
        clock.advance(1.0)
        return epochs(*args, **kwargs)

    monkeypatch.setattr(rl.RunRecorder, "_evaluate", slow_evaluate)
    monkeypatch.setattr(rl, "clipped_policy_epochs", timed_epochs)
    cfg = _cfg("ppo_maniskill", caches, "env.num_envs=2", "env.reward_mode=normalized_dense",
               "ppo.iterations=2", "ppo.chunks_per_iteration=10", "ppo.epochs=2",
               "ppo.minibatch_size=5", "ppo.actor_lr=1e-4", "ppo.target_kl=null")
    summary = _recipe("ppo_maniskill").run_ppo(cfg, run_dir=tmp_path / "run")
    _check_summary(summary, tmp_path / "run", "PPO")
    assert summary["eval_clip_actions"] is False  # the default: evaluated as trained, unclipped
    first = summary["train_stats"][0]
    assert abs(first["first_mean_ratio"] - 1.0) < 1e-3  # fresh data, first minibatch
    assert summary["chunks"] == 20 and summary["gradient_steps"] == 8
    assert first["reward_per_chunk"] > 0  # dense reward reaches GAE
    sft = torch.load(summary["sft_checkpoint"], weights_only=True)["state_dict"]
    tuned = torch.load(summary["checkpoint"], weights_only=True)["state_dict"]
    assert any(not torch.equal(sft[k], tuned[k]) for k in sft if "action_expert" in k)
    # adapted and baseline at updates 0 and 1 and at the end: all of it evaluation time, none training time
    assert len(evaluations) == 6 and summary["time"]["eval_s"] == 6 * 100.0
    assert summary["time"]["train_s"] == 2 * 1.0 and [p["train_s"] for p in summary["curve"]] == [0.0, 1.0, 2.0]
    # a second run into the same run_dir is refused before any work: the finished run stays
    before = (tmp_path / "run" / "summary.json").read_text()
    with pytest.raises(FileExistsError, match="already holds a PPO run"):
        _recipe("ppo_maniskill").run_ppo(cfg, run_dir=tmp_path / "run")
    assert (tmp_path / "run" / "summary.json").read_text() == before


def test_a_crash_after_a_curve_point_keeps_that_points_policy(caches, tmp_path, monkeypatch):
    from torchrl_oes import rl

    epochs, calls = rl.clipped_policy_epochs, []

    def crashing_second_time(*args, **kwargs):  # the run dies in its second iteration
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("iteration 2 broke")
        return epochs(*args, **kwargs)

    monkeypatch.setattr(rl, "clipped_policy_epochs", crashing_second_time)
    cfg = _cfg("ppo_maniskill", caches, "env.num_envs=2", "ppo.iterations=3", "ppo.chunks_per_iteration=10",
               "ppo.epochs=1", "ppo.minibatch_size=10", "ppo.target_kl=null")
    with pytest.raises(RuntimeError, match="iteration 2 broke"):
        _recipe("ppo_maniskill").run_ppo(cfg, run_dir=tmp_path / "run")
    saved = FlowMatchingActor.load_checkpoint(tmp_path / "run" / "ppo_actor.pt")
    assert saved.checkpoint_extra["ppo_iterations"] == 1  # the policy of the curve point after iteration 1
    assert not list((tmp_path / "run").glob(".*.tmp"))  # written whole, then moved into place


@pytest.mark.parametrize("name", ["ppo_maniskill", "grpo_maniskill"])
def test_a_failure_after_the_train_env_is_built_closes_it(caches, tmp_path, monkeypatch, name):
    from torchrl_oes import rl

    made = record_returns(monkeypatch, rl, "make_train_env")

    def broken(self, *args, **kwargs):
        raise RuntimeError("the first evaluation broke")

    monkeypatch.setattr(rl.RunRecorder, "eval_point", broken)
    extra = ["ppo.iterations=1", "ppo.chunks_per_iteration=10"] if name.startswith("ppo") else ["grpo.iterations=1"]
    cfg = _cfg(name, caches, "env.num_envs=2", *extra)
    run = getattr(_recipe(name), "run_ppo" if name.startswith("ppo") else "run_grpo")
    with pytest.raises(RuntimeError, match="the first evaluation broke"):
        run(cfg, run_dir=tmp_path / "run")
    assert made and made[0].is_closed  # its workers do not outlive the error (they hung the process)


def test_grpo_recipe_runs(caches, tmp_path, monkeypatch):
    cfg = _cfg("grpo_maniskill", caches, "env.num_envs=1", "env.reward_mode=normalized_dense",
               "env.scenes.mode=pool", "env.scenes.num_scenes=3", "grpo.iterations=2",
               "grpo.group_size=2", "grpo.groups_per_iteration=1", "grpo.minibatch_size=8",
               "eval.every=0", "eval.every_chunks=1",  # the curve by chunks alone, from update 0
               "eval.clip_actions=true")  # evaluated as Online-ES evaluates (clipped to [-1, 1])
    from torchrl_oes import evaluation

    clips, make = [], evaluation.make_policy_env

    def recording_make(*args, **kwargs):
        clips.append(kwargs.get("clip_actions"))
        return make(*args, **kwargs)

    monkeypatch.setattr(evaluation, "make_policy_env", recording_make)
    summary = _recipe("grpo_maniskill").run_grpo(cfg, run_dir=tmp_path / "run")
    _check_summary(summary, tmp_path / "run", "GRPO")
    assert summary["eval_clip_actions"] is True and clips and set(clips) == {(-1.0, 1.0)}
    # the checkpoint names the pool it was trained on (the evaluation CLI's default pool)
    extra = FlowMatchingActor.load_checkpoint(summary["checkpoint"]).checkpoint_extra
    assert extra["train_scenes"] == dict(summary["scenes"]) and extra["train_scenes"]["num_scenes"] == 3
    # and the horizon / sim it was trained with (the evaluation CLI's defaults), not the SFT's
    assert (extra["max_episode_steps"], extra["sim_backend"]) == (int(cfg.env.max_episode_steps), "cpu")
    stats = summary["train_stats"]
    assert [len(s["scene_seeds"]) for s in stats] == [1, 1]  # one scene per group
    assert stats[0]["scene_seeds"] != stats[1]["scene_seeds"]  # the next group, the next scene
    assert summary["episodes"] == 4
    assert abs(stats[0]["first_mean_ratio"] - 1.0) < 1e-3


def test_budget_bar_counts_chunks_when_a_chunk_budget_ends_the_run():
    from torchrl_oes.rl import budget_bar  # enabled bars (a disabled tqdm does not count)

    bar, advance = budget_bar("PPO", 1000, None, disable=False)
    advance(128)
    assert (bar.total, bar.n) == (1000, 1)  # no budget: iterations
    bar, advance = budget_bar("PPO", 1000, 300, chunks_per_iteration=128, disable=False)
    for _ in range(3):  # 384 chunks: the last iteration overshoots the budget, the bar stops full
        advance(128)
    assert (bar.total, bar.n) == (300, 300)
    bar, advance = budget_bar("PPO", 2, 300, chunks_per_iteration=128, disable=False)
    assert bar.total == 256  # the iterations end the run before the budget
    bar, advance = budget_bar("GRPO", 1000, 300, disable=False)  # iterations of varying size
    advance(170)
    assert (bar.total, bar.n) == (300, 170)


def test_training_env_truncates_at_the_time_limit_and_gae_bootstraps_there():
    torch.manual_seed(0)
    flow = make_flow_actor(35, 4, 8, hidden=16, depth=1, num_steps=2)  # PushCube state / ee-delta
    policy = FlowSDEActor(flow, sigma=0.01)
    env_cfg = OmegaConf.create({"num_envs": 1, "sim_backend": "cpu", "parallel": False,
                                "max_episode_steps": 16, "reward_mode": "sparse"})
    sft_env = OmegaConf.create({"env_id": "PushCube-v1", "control_mode": "pd_ee_delta_pos"})
    env = make_train_env(flow, sft_env, env_cfg, scenes={"mode": "fixed", "seed": 1000}, seed=0)
    collector = Collector(env, policy, frames_per_batch=3, total_frames=3,
                          auto_register_policy_transforms=False)
    data = next(iter(collector))
    collector.shutdown()
    # 16 steps = 2 chunks: chunk 1 hits the time limit (truncated, not terminated), chunk 2 is the
    # next episode; the "next" observation of chunk 1 is the pre-reset one (what GAE bootstraps on)
    assert data["next", "truncated"].flatten().tolist() == [False, True, False]
    assert not data["next", "terminated"].any() and not data["next", "success"].any()
    assert not torch.equal(data["next", "observation"][..., 1, :], data["observation"][..., 2, :])
    critic = make_critic(flow, hidden=8, depth=1)
    last = [m for m in critic.modules() if isinstance(m, nn.Linear)][-1]
    nn.init.constant_(last.bias, 1.0)  # V = 1 everywhere
    GAE(gamma=0.5, lmbda=1.0, value_network=critic, average_gae=False)(data)
    # truncation: A = r + 0.5 V(next) - V = -0.5 (bootstrapped); termination would give -1
    assert data["advantage"][..., 1, 0].item() == pytest.approx(-0.5)


def test_compare_benchmark_smoke(caches, tmp_path):
    compare = load_script("benchmarks/compare.py")
    result = compare.main([
        "--seeds", "0", "--scenes", "fixed", "--budget-chunks", "20", "--evals", "1",
        "--eval-episodes", "1", "--final-episodes", "1", "--num-envs", "1", "--out", str(tmp_path),
        "--sft", *sft_overrides(caches),
        "--oes", "oes.omega_size=1", "oes.success_fraction=1.0", "oes.max_episodes_without_fill=3",
        "--ppo", "ppo.chunks_per_iteration=10", "ppo.minibatch_size=5",
        "--grpo", "grpo.group_size=2", "grpo.groups_per_iteration=1",
    ])
    agg = result["aggregate"]["fixed"]
    assert set(agg) == {"sft", "oes", "ppo", "grpo"}
    assert agg["ppo"]["seed_ci"] is None  # one training seed: no spread to show
    assert agg["ppo"]["chunks_used"] == [20] and agg["grpo"]["chunks_used"][0] >= 20
    assert "SFT-only" in result["table"] and Path(result["plot"]).is_file()
    assert (tmp_path / "results.json").is_file() and (tmp_path / "table.txt").is_file()


def test_reseed_after_sft_leaves_the_rng_where_a_cache_hit_does(tmp_path):
    # a cache miss trains the SFT in-process and reseeds torch; afterwards the training seed must
    # count again, with the state a cache hit (seed, then the checkpoint's load) leaves
    from torchrl_oes.rl import reseed_after_sft
    from torchrl_oes.sft import load_sft_checkpoint

    path = tmp_path / "actor.pt"
    make_flow_actor(3, 2, 4, hidden=16, depth=1, num_steps=3).save_checkpoint(path, extra={})
    torch.manual_seed(5)
    load_sft_checkpoint(path)
    hit = torch.randn(4)
    torch.manual_seed(123)  # what an in-process SFT training leaves behind, whatever the seed
    torch.randn(10)
    reseed_after_sft(5, path)
    assert torch.equal(torch.randn(4), hit)
    reseed_after_sft(6, path)
    assert not torch.equal(torch.randn(4), hit)


def test_target_kl_stops_before_stepping_on_a_minibatch_past_it():
    # a fake loss whose kl_approx is the minibatch's index: with target_kl = 1.5 the minibatches 0
    # and 1 are stepped on, minibatch 2 is measured but not stepped on, and nothing runs after it
    weight = nn.Parameter(torch.zeros(()))
    optim = torch.optim.SGD([weight], lr=1.0)
    seen = []

    class Buffer:
        def sample(self):
            seen.append(len(seen))
            return seen[-1]

    def loss_fn(i):
        return {"loss_objective": -weight, "mean_ratio": torch.tensor(1.0 + i),
                "kl_approx": torch.tensor(float(i))}

    metrics, steps, first_ratio, stopped = clipped_policy_epochs(
        loss_fn, Buffer(), optim, [weight], epochs=2, minibatches=3, grad_clip=None, target_kl=1.5)
    assert stopped and steps == 2 and seen == [0, 1, 2]
    assert float(weight) == 2.0  # two SGD steps of +1: none on the minibatch past the target
    assert first_ratio == 1.0 and metrics["kl_approx"] == 1.0  # its metrics are averaged in
    # without a target every minibatch of every epoch is stepped on
    seen.clear()
    _, steps, _, stopped = clipped_policy_epochs(
        loss_fn, Buffer(), optim, [weight], epochs=2, minibatches=3, grad_clip=None, target_kl=None)
    assert not stopped and steps == 6 and float(weight) == 8.0


def test_compare_reports_the_training_seeds_spread_and_refuses_no_final_episodes(tmp_path, capsys):
    compare = load_script("benchmarks/compare.py")
    # 120 / 180 / 190 of 200: the pooled Wilson interval is narrow, the seeds' t-interval is not
    lo, hi = compare.seed_interval([0.6, 0.9, 0.95])
    assert lo == pytest.approx(0.8167 - 4.3027 * 0.1893 / 3 ** 0.5, abs=1e-3) and hi == 1.0  # clipped
    assert compare.seed_interval([0.5]) is None
    with pytest.raises(SystemExit):
        compare.main(["--final-episodes", "0", "--out", str(tmp_path)])
    assert "--final-episodes must be >= 1" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing ran


def test_the_critic_reads_several_observation_entries_as_the_actor_does():
    from tensordict import TensorDict

    from torchrl_oes.modules import make_flow_actor

    actor = make_flow_actor(obs_dim=5, action_dim=2, chunk_size=4, hidden=8, num_steps=2,
                            in_keys=["observation", "extra"])
    critic = make_critic(actor, hidden=8, depth=1)
    td = TensorDict({"observation": torch.randn(3, 3), "extra": torch.randn(3, 2)}, batch_size=[3])
    assert critic(td)["state_value"].shape == (3, 1)
