"""OnlineESLoss: closed-form gradient, ES sanity, a plain TorchRL loop, keys, bad inputs."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.transforms import ActionScaling

from torchrl_oes.data import SuccessRatioSampler
from torchrl_oes.modules import make_flow_actor
from torchrl_oes.objectives import OnlineESLoss
from torchrl_oes.testing import ToyChunkEnv, ToyChunkPolicy
from torchrl_oes.transforms import TrajectoryPerturbation

H, A, OBS = 4, 2, 3


def fresh_batch(policy, n=12, sigma=0.1, num_traj=4, seed=0):
    """Chunks collected by `policy` (τ, z) with τ̂ = τ + ε, J per trajectory."""
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({"observation": torch.randn(n, OBS, generator=g)}, batch_size=[n])
    with torch.no_grad():
        policy(td)
    eps = sigma * torch.randn(n, H, A, generator=g)
    td["next", "action_executed"] = td["action"] + eps
    traj = torch.arange(n) % num_traj
    J_traj = torch.tensor([1.0, -1.0, 1.0, 1.0, -1.0, 1.0])[:num_traj]
    td["collector", "traj_ids"] = traj
    td["feedback"] = J_traj[traj]
    return td, eps


def make_policy(seed=0, **kwargs):
    torch.manual_seed(seed)
    return ToyChunkPolicy(OBS, H, A, generator=torch.Generator().manual_seed(seed), **kwargs)


# ---------------------------------------------------------------------------- (a) gradient
@pytest.mark.parametrize(
    "average, chunk_reduction", [("trajectories", "sum"), ("chunks", "sum"), ("trajectories", "mean")]
)
def test_gradient_matches_closed_form(average, chunk_reduction):
    policy = make_policy()
    td, eps = fresh_batch(policy)
    loss_fn = OnlineESLoss(policy, average=average, chunk_reduction=chunk_reduction)
    out = loss_fn(td)
    out["loss_oes"].backward()

    # closed form for chunk = W x + b, x = [enc(obs), z]: dL/dW = -2 c Σ_k J_k ε_k x_kᵀ
    with torch.no_grad():
        x = torch.cat([policy.encoder(td["observation"]), td["flow_noise"].flatten(-2)], -1)
    n_omega = td["collector", "traj_ids"].unique().numel()
    c = 1.0 / (n_omega if average == "trajectories" else td.numel())
    if chunk_reduction == "mean":
        c /= H * A
    J = td["feedback"]
    e = eps.flatten(-2)
    grad_W = -2 * c * torch.einsum("k,ki,kj->ij", J, e, x)
    grad_b = -2 * c * (J[:, None] * e).sum(0)
    torch.testing.assert_close(policy.action_expert.weight.grad, grad_W, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(policy.action_expert.bias.grad, grad_b, rtol=1e-4, atol=1e-6)
    # frozen encoder: no gradient
    assert policy.encoder.weight.grad is None and policy.encoder.bias.grad is None
    # loss value: paper's estimator
    sq = eps.pow(2).sum((-2, -1)) if chunk_reduction == "sum" else eps.pow(2).mean((-2, -1))
    expected = (J * sq).sum() / (n_omega if average == "trajectories" else td.numel())
    torch.testing.assert_close(out["loss_oes"], expected)


def test_metrics_on_fresh_data():
    policy = make_policy()
    td, eps = fresh_batch(policy, sigma=0.2)
    out = OnlineESLoss(policy)(td)
    assert out["drift"] < 1e-5  # regenerated == collected at the same parameters
    torch.testing.assert_close(out["noise_norm"], eps.flatten(-2).norm(dim=-1).mean())
    assert int(out["num_success"]) == 3 and int(out["num_failure"]) == 1  # per trajectory
    assert int(out["num_trajectories"]) == 4 and int(out["num_chunks"]) == 12
    torch.testing.assert_close(out["feedback_mean"], torch.tensor(0.5))
    for key, value in out.items():
        if key != "loss_oes":
            assert not value.requires_grad, key
    # without trajectory ids everything is per chunk
    out = OnlineESLoss(policy)(td.exclude(("collector", "traj_ids")))
    assert int(out["num_success"]) == 9 and int(out["num_failure"]) == 3
    # without τ there is no drift / noise_norm
    loss = OnlineESLoss(policy)
    out = loss(td.exclude("action"))  # no tau: the two metrics are NaN, every out_key is there
    assert set(loss.out_keys) <= set(out.keys()) and out["drift"].isnan() and out["noise_norm"].isnan()


def test_reductions_mask_and_weights():
    policy = make_policy()
    td, eps = fresh_batch(policy)
    per_chunk = OnlineESLoss(policy, reduction="none")(td)["loss_oes"]
    assert per_chunk.shape == (12,)
    torch.testing.assert_close(per_chunk, td["feedback"] * eps.pow(2).sum((-2, -1)))
    total = OnlineESLoss(policy, reduction="sum")(td)["loss_oes"]
    torch.testing.assert_close(total, per_chunk.sum())
    # padding: masked chunks (even with NaN) are ignored, |Ω| counts unmasked trajectories
    padded = torch.cat([td, td[:2]])
    padded["next", "action_executed"][-2:] = float("nan")
    padded["collector", "mask"] = torch.tensor([True] * 12 + [False] * 2)[:, None]
    padded_loss = OnlineESLoss(policy)(padded)["loss_oes"]
    torch.testing.assert_close(padded_loss, total / 4)
    padded_loss.backward()
    assert torch.isfinite(policy.action_expert.weight.grad).all()
    # NaN anywhere in a masked chunk (observation, z, J, weight) reaches neither loss nor gradient
    grad = policy.action_expert.weight.grad.clone()
    for key in ("observation", "flow_noise", "feedback", "trajectory_weight"):
        poisoned = padded.clone()
        if key == "trajectory_weight":
            poisoned[key] = torch.ones(14)
        poisoned[key][-2:] = float("nan")
        policy.zero_grad()
        out = OnlineESLoss(policy)(poisoned)["loss_oes"]
        torch.testing.assert_close(out, padded_loss.detach(), msg=key)
        out.backward()
        torch.testing.assert_close(policy.action_expert.weight.grad, grad, msg=key)
    # per-trajectory weights: mean divides by Σ_i w_i
    w_traj = torch.tensor([1.0, 2.0, 0.5, 1.5])
    td["trajectory_weight"] = w_traj[td["collector", "traj_ids"]]
    weighted = OnlineESLoss(policy)(td)["loss_oes"]
    torch.testing.assert_close(weighted, (per_chunk * td["trajectory_weight"]).sum() / w_traj.sum())


def test_success_only_feedback():
    policy = make_policy()
    td, eps = fresh_batch(policy)
    td["feedback"] = (td["feedback"] > 0).float()
    out = OnlineESLoss(policy, feedback="success_only")(td)
    expected = (td["feedback"] * eps.pow(2).sum((-2, -1))).sum() / 4
    torch.testing.assert_close(out["loss_oes"], expected)
    assert int(out["num_failure"]) == 1


# ---------------------------------------------------------------------------- (b) ES sanity
def test_es_raises_expected_feedback():
    """Black box J = +1 if ||τ̂ - target|| < r else -1; perturbation + loss climb it."""
    torch.manual_seed(0)
    target = torch.full((H, A), 0.5)
    env = TransformedEnv(
        ToyChunkEnv(batch_size=(64,), chunk_size=H, action_dim=A, task="match", max_chunks=1,
                    radius=1.3, target_chunk=target),
        TrajectoryPerturbation(sigma=0.3, seed=0),
    )
    policy = ToyChunkPolicy(A, H, A, noise_scale=0.0, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        policy.action_expert.bias.zero_()
    loss_fn = OnlineESLoss(policy)
    optim = torch.optim.SGD(loss_fn.parameters(), lr=0.05)

    def success_rate():
        with torch.no_grad():
            return torch.stack(
                [env.rollout(1, policy)["next", "success"].float().mean() for _ in range(10)]
            ).mean()

    before = success_rate()
    for _ in range(30):
        with torch.no_grad():
            data = env.rollout(1, policy).squeeze(-1)
        data["feedback"] = data["next", "success"].squeeze(-1).float() * 2 - 1
        loss = loss_fn(data)["loss_oes"]
        optim.zero_grad()
        loss.backward()
        optim.step()
    after = success_rate()
    assert before < 0.2
    assert after > before + 0.4, (before, after)


# ---------------------------------------------------------------------------- (c) TorchRL loop
def test_plain_torchrl_loop():
    torch.manual_seed(0)
    perturbation = TrajectoryPerturbation(sigma=0.3, seed=0)
    env = TransformedEnv(
        ToyChunkEnv(batch_size=(4,), chunk_size=H, action_dim=A, max_chunks=3, radius=0.35),
        Compose(ActionScaling(loc=0.0, scale=1.0), perturbation),
    )
    policy = ToyChunkPolicy(A, H, A, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        policy.action_expert.bias.fill_(0.3)  # heads to the goal: some successes, some failures
    collector = Collector(
        env, policy, frames_per_batch=16, total_frames=16 * 12, auto_register_policy_transforms=False
    )
    sampler = SuccessRatioSampler(num_trajectories=4, success_fraction=0.75)
    rb = ReplayBuffer(storage=LazyTensorStorage(1000), sampler=sampler, batch_size=4)
    loss_fn = OnlineESLoss(policy)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=1e-3)
    initial = policy.action_expert.weight.detach().clone()
    logs = []
    for data in collector:
        rb.extend(data.reshape(-1))
        while rb.can_sample():
            omega = rb.sample()
            out = loss_fn(omega)
            optim.zero_grad()
            out["loss_oes"].backward()
            optim.step()
            sampler.update_policy_version()
            perturbation.step_schedule()
            logs.append(out)
    collector.shutdown()
    assert len(logs) >= 2
    first = logs[0]
    assert float(first["drift"]) < 1e-5  # first Ω: collected with the current parameters
    assert int(first["num_success"]) >= 3 and int(first["num_success"]) + int(first["num_failure"]) == 4
    assert all(torch.isfinite(o["loss_oes"]) for o in logs)
    assert 0.1 < float(first["noise_norm"]) < 1.5  # ~ σ sqrt(H A) = 0.85, less after clipping
    # the collector's policy is the optimized one (parameters shared with the loss)
    assert not torch.equal(policy.action_expert.weight, initial)
    assert int(perturbation.update_idx) == len(logs)


# ---------------------------------------------------------------------------- (d) keys
def test_set_keys_nested():
    policy = make_policy()
    td, _ = fresh_batch(policy)
    reference = OnlineESLoss(policy)(td)["loss_oes"]
    nested = TensorDict(
        {
            ("agent", "obs"): td["observation"],
            ("agent", "z"): td["flow_noise"],
            ("agent", "tau"): td["action"],
            ("oes", "executed"): td["next", "action_executed"],
            ("oes", "J"): td["feedback"][:, None],  # [*B, 1] is accepted too
            ("oes", "traj"): td["collector", "traj_ids"],
        },
        batch_size=td.batch_size,
    )
    loss_fn = OnlineESLoss(policy)
    loss_fn.set_keys(
        observation=("agent", "obs"),
        noise=("agent", "z"),
        action=("agent", "tau"),
        executed_action=("oes", "executed"),
        feedback=("oes", "J"),
        traj_ids=("oes", "traj"),
        mask=("oes", "valid"),
    )
    assert loss_fn.loss_mask_key == ("oes", "valid")
    assert ("agent", "obs") in loss_fn.in_keys and ("oes", "executed") in loss_fn.in_keys
    out = loss_fn(nested)
    torch.testing.assert_close(out["loss_oes"], reference)
    assert out["drift"] < 1e-5
    # an actor reading nested observation keys itself
    nested_policy = make_policy(in_keys=[("agent", "obs")], noise_key=("agent", "z"))
    nested_policy.load_state_dict(policy.state_dict())
    loss_fn = OnlineESLoss(nested_policy)
    assert loss_fn.tensor_keys.noise == ("agent", "z")  # the actor's noise_key
    loss_fn.set_keys(executed_action=("oes", "executed"), feedback=("oes", "J"), traj_ids=("oes", "traj"))
    torch.testing.assert_close(loss_fn(nested)["loss_oes"], reference)
    # set_keys(noise=None) goes back to the actor's noise_key, not the class default "flow_noise"
    loss_fn.set_keys(noise=("other", "z"))
    loss_fn.set_keys(noise=None)
    assert loss_fn.tensor_keys.noise == ("agent", "z")
    torch.testing.assert_close(loss_fn(nested)["loss_oes"], reference)
    with pytest.raises(ValueError, match="not an accepted"):
        loss_fn.set_keys(sigma="x")


# ---------------------------------------------------------------------------- (e) bad input
def test_the_toy_policy_refuses_a_chunk_size_it_cannot_emit():
    for bad in (None, 0, 2.5, True):
        with pytest.raises(ValueError, match="ToyChunkPolicy: chunk_size must be an int >= 1"):
            ToyChunkPolicy(OBS, bad, A)


def test_missing_keys_are_named():
    policy = make_policy()
    td, _ = fresh_batch(policy)
    loss_fn = OnlineESLoss(policy)
    for key in ["observation", "flow_noise", ("next", "action_executed"), "feedback"]:
        with pytest.raises(KeyError) as err:
            loss_fn(td.exclude(key))
        assert "missing" in err.value.args[0] and repr(key) in err.value.args[0]


def test_shape_mismatch_shows_both_shapes():
    policy = make_policy()
    td, _ = fresh_batch(policy)
    td["next", "action_executed"] = torch.zeros(12, H + 1, A)
    with pytest.raises(ValueError, match=r"\(12, 5, 2\).*\(12, 4, 2\)"):
        OnlineESLoss(policy)(td)
    td, _ = fresh_batch(policy)
    td["feedback"] = torch.ones(12, 3)
    with pytest.raises(ValueError, match="feedback"):
        OnlineESLoss(policy)(td)


def test_nan_and_bad_feedback():
    policy = make_policy()
    td, _ = fresh_batch(policy)
    bad = td.clone()
    bad["next", "action_executed"][3, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        OnlineESLoss(policy)(bad)
    bad = td.clone()
    bad["feedback"][0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        OnlineESLoss(policy)(bad)
    bad = td.clone()
    bad["feedback"] = torch.where(bad["feedback"] < 0, 0.0, 1.0)
    with pytest.raises(ValueError, match="failure_aware.*success_only"):
        OnlineESLoss(policy)(bad)  # 0 is not failure-aware feedback
    with pytest.raises(ValueError, match="success_only"):
        OnlineESLoss(policy, feedback="success_only")(td)  # -1 is not success-only feedback
    bad = td.clone()
    bad["feedback"][0] = 0.5  # neither mode's value: the hint must not send the user to the other mode
    with pytest.raises(ValueError, match="No feedback mode takes these values") as err:
        OnlineESLoss(policy)(bad)
    assert "Use feedback=" not in str(err.value)
    bad = td.clone()
    bad["feedback"][0] = -bad["feedback"][0]
    with pytest.raises(ValueError, match="same trajectory"):
        OnlineESLoss(policy)(bad)
    bad = td.clone()
    bad["trajectory_weight"] = torch.ones(12)
    unweighted = OnlineESLoss(policy)(td)["loss_oes"]
    torch.testing.assert_close(OnlineESLoss(policy)(bad)["loss_oes"], unweighted)  # one weight per trajectory: fine
    bad["trajectory_weight"][0] = 2.0
    with pytest.raises(ValueError, match="weights 'trajectory_weight' differ between chunks of the same trajectory"):
        OnlineESLoss(policy)(bad)
    # per-chunk weights are well defined for a mean over chunks: chunk 0 counts twice
    per_chunk = OnlineESLoss(policy, reduction="none")(td)["loss_oes"]
    torch.testing.assert_close(OnlineESLoss(policy, average="chunks")(bad)["loss_oes"],
                               (per_chunk.sum() + per_chunk[0]) / 13)


def test_a_per_step_mask_is_refused_by_name():
    policy = make_policy()
    td, _ = fresh_batch(policy)
    td["collector", "mask"] = torch.ones(12, H, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"mask \('collector', 'mask'\) has shape \(12, 4\).*one value per chunk"):
        OnlineESLoss(policy)(td)


def test_the_actor_s_input_errors_name_the_renamed_data_keys():
    """The loss hands the actor its inputs under the actor's key names; an error the actor raises
    about them must also name the keys of the user's batch."""
    torch.manual_seed(0)
    actor = make_flow_actor(obs_dim=OBS, action_dim=A, chunk_size=H, hidden=16, num_steps=3)
    td = TensorDict({"observation": torch.randn(6, OBS)}, batch_size=[6])
    with torch.no_grad():
        actor(td)
    data = TensorDict({("agent", "obs"): td["observation"], ("agent", "z"): td["flow_noise"],
                       ("next", "action_executed"): td["action"], "feedback": torch.ones(6)}, batch_size=[6])
    loss_fn = OnlineESLoss(actor)
    loss_fn.set_keys(observation=("agent", "obs"), noise=("agent", "z"))
    loss_fn(data)  # fine as it is
    bad = data.clone()
    bad["agent", "obs"] = torch.randn(6, OBS + 1)
    with pytest.raises(ValueError, match=r"last dim 4.*'observation' from \('agent', 'obs'\)"):
        loss_fn(bad)
    bad = data.clone()
    bad["agent", "z"] = bad["agent", "z"].double()
    with pytest.raises(ValueError, match=r"float64.*'flow_noise' from \('agent', 'z'\)"):
        loss_fn(bad)
    # without renaming, the actor's own message is passed on unchanged
    with pytest.raises(ValueError) as err:
        OnlineESLoss(actor)(td.set("observation", torch.randn(6, OBS + 1)).set(
            ("next", "action_executed"), td["action"]).set("feedback", torch.ones(6)))
    assert "OnlineESLoss hands" not in str(err.value)


def test_bad_construction():
    with pytest.raises(TypeError, match="regenerate"):
        OnlineESLoss(torch.nn.Linear(2, 2))
    policy = make_policy()
    with pytest.raises(ValueError, match="feedback"):
        OnlineESLoss(policy, feedback="binary")
    with pytest.raises(ValueError, match="average"):
        OnlineESLoss(policy, average="episodes")


def test_flow_matching_actor_drop_in():
    """The project's FlowMatchingActor works as is (convert_to_functional + regenerate)."""
    torch.manual_seed(0)
    encoder = torch.nn.Linear(OBS, OBS)
    actor = make_flow_actor(
        obs_dim=OBS, action_dim=A, chunk_size=H, hidden=16, num_steps=3, encoder=encoder
    )
    td = TensorDict({"observation": torch.randn(6, OBS)}, batch_size=[6])
    with torch.no_grad():
        actor(td)
    td["next", "action_executed"] = td["action"] + 0.1 * torch.randn(6, H, A)
    td["feedback"] = torch.tensor([1.0, 1.0, -1.0, -1.0, 1.0, 1.0])
    td["collector", "traj_ids"] = torch.tensor([0, 0, 1, 1, 2, 2])
    out = OnlineESLoss(actor)(td)
    out["loss_oes"].backward()
    assert float(out["drift"]) < 1e-5
    assert all(p.grad is not None for p in actor.action_expert.parameters())
    assert all(p.grad is None for p in encoder.parameters())


# ---------------------------------------------------------------------------- (a') ES baseline
@pytest.mark.parametrize("with_weights", [False, True])
def test_mean_baseline_gradient_matches_closed_form(with_weights):
    """baseline="mean": ∇L = -2/|Ω| Σ (J_i - b) ε ∇τ, b the (weighted) trajectory mean of J."""
    policy = make_policy()
    td, eps = fresh_batch(policy, n=15, num_traj=5)  # trajectories of 3 chunks, J = +,-,+,+,-
    traj = td["collector", "traj_ids"]
    J_traj = torch.tensor([1.0, -1.0, 1.0, 1.0, -1.0])
    w_traj = torch.tensor([1.0, 2.0, 0.5, 1.5, 1.0]) if with_weights else torch.ones(5)
    if with_weights:
        td["trajectory_weight"] = w_traj[traj]
    out = OnlineESLoss(policy, baseline="mean")(td)
    out["loss_oes"].backward()
    b = (w_traj * J_traj).sum() / w_traj.sum()
    torch.testing.assert_close(out["feedback_baseline"], b)
    torch.testing.assert_close(out["feedback_mean"], J_traj.mean())  # the raw J, not centered
    with torch.no_grad():
        x = torch.cat([policy.encoder(td["observation"]), td["flow_noise"].flatten(-2)], -1)
    Jc = (J_traj - b)[traj] * w_traj[traj]
    e = eps.flatten(-2)
    grad_W = -2 / w_traj.sum() * torch.einsum("k,ki,kj->ij", Jc, e, x)
    torch.testing.assert_close(policy.action_expert.weight.grad, grad_W, rtol=1e-4, atol=1e-6)
    # unequal trajectory lengths: b is a mean over trajectories, not over chunks
    uneven = td[:13]  # the last trajectory keeps 2 chunks, the one before it 2 as well
    per_traj = torch.stack([J_traj[i] for i in uneven["collector", "traj_ids"].unique()])
    w = w_traj[uneven["collector", "traj_ids"].unique()]
    torch.testing.assert_close(
        OnlineESLoss(policy, baseline="mean")(uneven)["feedback_baseline"], (w * per_traj).sum() / w.sum()
    )


def test_mean_baseline_makes_the_feedback_modes_agree():
    """Centered, J = ±1 is twice J = 1/0; an all-success batch carries no gradient."""
    grads = {}
    for mode in ("failure_aware", "success_only"):
        policy = make_policy()
        td, _ = fresh_batch(policy)
        if mode == "success_only":
            td["feedback"] = (td["feedback"] > 0).float()
        OnlineESLoss(policy, feedback=mode, baseline="mean")(td)["loss_oes"].backward()
        grads[mode] = policy.action_expert.weight.grad.clone()
    torch.testing.assert_close(grads["failure_aware"], 2 * grads["success_only"])
    # without the baseline they differ (the success term's weight is not the same)
    policy = make_policy()
    td, _ = fresh_batch(policy)
    OnlineESLoss(policy)(td)["loss_oes"].backward()
    assert not torch.allclose(policy.action_expert.weight.grad, grads["failure_aware"])
    policy = make_policy()
    td, _ = fresh_batch(policy)
    td["feedback"] = torch.ones_like(td["feedback"])
    out = OnlineESLoss(policy, baseline="mean")(td)
    out["loss_oes"].backward()
    assert float(out["loss_oes"].detach()) == 0.0 and not policy.action_expert.weight.grad.any()
    with pytest.raises(ValueError, match="baseline must be"):
        OnlineESLoss(policy, baseline="median")


def test_mean_baseline_lowers_the_variance_of_a_mostly_successful_batch():
    """Same ε draws, J mostly +1: the centered gradient scatters less around the same mean."""
    policy = make_policy()
    g = torch.Generator().manual_seed(1)
    plain, centered = [], []
    for rep in range(200):
        td, _ = fresh_batch(policy, n=20, num_traj=1, seed=rep)
        td["collector", "traj_ids"] = torch.arange(20)
        td["feedback"] = torch.where(torch.rand(20, generator=g) < 0.9, 1.0, -1.0)
        for fn, store in ((OnlineESLoss(policy), plain), (OnlineESLoss(policy, baseline="mean"), centered)):
            policy.zero_grad()
            fn(td)["loss_oes"].backward()
            store.append(policy.action_expert.bias.grad.clone())
    plain, centered = torch.stack(plain), torch.stack(centered)
    # J independent of ε here: both estimate a zero direction; centering cuts the scatter
    assert centered.pow(2).sum(-1).mean() < 0.5 * plain.pow(2).sum(-1).mean()
