"""TrajectoryPerturbation: specs, recorded keys, schedules, mirrored / smooth noise, refit, seeding."""
from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.transforms import ActionScaling
from torchrl.envs.utils import check_env_specs

from torchrl_oes.envs import ChunkedAction
from torchrl_oes.testing import ToyChunkEnv, ToyChunkPolicy
from torchrl_oes.transforms import LinearSigma, StepwiseSigma, TrajectoryPerturbation

H, A = 6, 2


def make_env(transform, batch_size=(4,), **kwargs):
    return TransformedEnv(
        ToyChunkEnv(batch_size=batch_size, chunk_size=H, action_dim=A, **kwargs), transform
    )


def rollout(env, steps=5, seed=0):
    policy = ToyChunkPolicy(A, H, A, generator=torch.Generator().manual_seed(seed))
    return env.rollout(steps, policy, break_when_any_done=False)


@pytest.mark.parametrize("batch_size", [(), (4,)])
def test_check_env_specs_alone(batch_size):
    env = make_env(TrajectoryPerturbation(sigma=0.1, seed=0), batch_size)
    check_env_specs(env)
    for key in ("action_noise", "action_perturbed", "action_executed"):
        assert env.observation_spec[key].shape == (*batch_size, H, A)


def test_check_env_specs_in_compose_with_action_scaling():
    t = TrajectoryPerturbation(sigma=0.1, seed=0, mirrored=True, smoothing="poly", degree=2)
    env = make_env(Compose(ActionScaling(loc=0.1, scale=0.5), t))
    check_env_specs(env)
    data = rollout(env)
    # root action stays τ (normalized), recorded entries are in normalized units
    tau = data["action"]
    executed = data["next", "action_executed"]
    assert not torch.equal(tau, executed)
    assert (executed.abs() <= 1).all()


def test_recorded_keys_consistent():
    t = TrajectoryPerturbation(sigma=0.4, seed=0)
    env = make_env(t, (8,), radius=1e-6, max_chunks=10)  # no reset inside the rollout
    data = rollout(env, steps=4)
    tau = data["action"]
    eps = data["next", "action_noise"]
    perturbed = data["next", "action_perturbed"]
    executed = data["next", "action_executed"]
    torch.testing.assert_close(perturbed, tau + eps)
    torch.testing.assert_close(executed, (tau + eps).clamp(-1, 1))
    assert (executed.abs() > 0.999).any()  # sigma large enough that clipping happened
    # root copies lag one step (observation semantics), zeros right after reset
    assert (data["action_noise"][:, 0] == 0).all()
    torch.testing.assert_close(data["action_noise"][:, 1:], eps[:, :-1])


def test_executed_is_what_the_env_ran():
    """The env sees the perturbed (clipped) chunk, de-normalized by ActionScaling."""
    t = TrajectoryPerturbation(sigma=0.2, seed=0)
    scaling = ActionScaling(loc=0.0, scale=0.5)
    env = make_env(Compose(scaling, t), (3,))
    td = env.reset()
    td = ToyChunkPolicy(A, H, A)(td)
    seen = {}
    base_step = env.base_env._step

    def spy(tensordict):
        seen["action"] = tensordict["action"].clone()
        return base_step(tensordict)

    env.base_env._step = spy
    td = env.step(td)
    torch.testing.assert_close(seen["action"], 0.5 * td["next", "action_executed"])


def test_noise_std_statistics():
    t = TrajectoryPerturbation(sigma=0.07, seed=3)
    eps = t.draw_noise(torch.Size([2000, H, A]), 1, "cpu", torch.float32)
    assert abs(eps.mean().item()) < 0.003
    assert abs(eps.std().item() - 0.07) < 0.003


def test_smooth_noise_has_std_sigma_and_is_correlated():
    t = TrajectoryPerturbation(sigma=0.1, seed=3, noise="smooth", noise_length_scale=2.0)
    eps = t.draw_noise(torch.Size([4000, H, A]), 1, "cpu", torch.float32)
    assert abs(eps.std().item() - 0.1) < 0.005
    corr = torch.corrcoef(torch.stack([eps[:, 0, 0], eps[:, 1, 0]]))[0, 1]
    assert corr > 0.5


def test_mirrored_pairs_sum_to_zero_and_pair_ids():
    t = TrajectoryPerturbation(sigma=0.3, seed=0, mirrored=True)
    # radius ~0: no success, fixed horizon of 3 chunks, so paired rows always reset together
    env = make_env(t, (6,), max_chunks=3, radius=1e-6)
    data = rollout(env, steps=7)
    eps = data["next", "action_noise"]
    assert torch.count_nonzero(eps) > 0
    torch.testing.assert_close(eps[0::2] + eps[1::2], torch.zeros_like(eps[0::2]))
    pair = data["mirror_pair_id"].squeeze(-1)
    assert (pair[0::2] == pair[1::2]).all()
    assert len(set(pair[0::2, 0].tolist())) == 3  # distinct pairs
    # a new id after each (joint) reset, constant within an episode
    assert (pair[:, 0:3] == pair[:, :1]).all() and (pair[:, 3] != pair[:, 2]).all()
    torch.testing.assert_close(data["next", "mirror_pair_id"], data["mirror_pair_id"])


def test_mirrored_pair_ids_split_on_partial_reset():
    t = TrajectoryPerturbation(sigma=0.3, seed=0, mirrored=True)
    env = make_env(t, (4,))
    td = env.reset()
    old = td["mirror_pair_id"].squeeze(-1).clone()
    assert old[0] == old[1] and old[2] == old[3] and old[0] != old[2]
    reset = torch.tensor([True, False, True, True])
    td2 = env.reset(td.set("_reset", reset[:, None]))
    pair = td2["mirror_pair_id"].squeeze(-1)
    assert pair[0] != pair[1]  # row 0 restarted alone
    assert pair[1] == old[1]  # row 1 kept its id
    assert pair[2] == pair[3] and pair[2] != old[2]  # rows 2, 3 restarted together


def test_a_split_pair_gets_independent_noise():
    # after row 0 restarts alone, rows 0 and 1 run different pairs' episodes: no longer +eps / -eps
    t = TrajectoryPerturbation(sigma=0.3, seed=0, mirrored=True)
    env = make_env(t, (4,), radius=1e-6)
    policy = ToyChunkPolicy(A, H, A, generator=torch.Generator().manual_seed(0))
    td = env.reset()
    td = env.reset(td.set("_reset", torch.tensor([True, False, False, False])[:, None]))
    out = env.step(policy(td))
    eps = out["next", "action_noise"]
    pair = out["mirror_pair_id"].squeeze(-1)
    assert pair[0] != pair[1] and pair[2] == pair[3]
    torch.testing.assert_close(eps[2], -eps[3])  # the intact pair stays antithetic
    assert not torch.allclose(eps[0], -eps[1]) and not torch.allclose(eps[0], eps[1])
    assert 0.15 < eps[1].std().item() < 0.5  # the split row's own draw, std sigma


def test_the_perturbation_inside_batched_env_workers_is_refused():
    # each worker would hold a copy of the same noise stream (seeded; unseeded under fork: the
    # parent's global RNG), colliding pair ids, and a sigma schedule the loop cannot step
    for kwargs in ({"sigma": 0.2, "seed": 0}, {"sigma": 0.2, "mirrored": True},
                   {"sigma": 0.2, "generator": torch.Generator()}, {"sigma": 0.2},
                   {"sigma_schedule": LinearSigma(0.3, 0.03, 10)}):
        def make(kwargs=kwargs):
            return make_env(TrajectoryPerturbation(**kwargs), ())

        with pytest.raises(RuntimeError, match="cannot live inside a SerialEnv/ParallelEnv worker"):
            SerialEnv(2, make)


def test_an_invalid_scheduled_sigma_leaves_the_schedule_where_it_was():
    t = TrajectoryPerturbation(sigma_schedule=lambda u: 0.05 if u < 2 else float("nan"))
    assert t.step_schedule() == pytest.approx(0.05) and int(t.update_idx) == 1
    with pytest.raises(ValueError, match="sigma"):
        t.step_schedule()
    assert int(t.update_idx) == 1 and float(t.sigma) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="LinearSigma: start and end must be finite"):
        LinearSigma(0.3, float("inf"), 10)


def test_clone_shares_the_state_and_deepcopy_does_not():
    """TorchRL clones the transforms of a nested TransformedEnv: the clone must stay steered by the
    original (σ schedule, on / off, noise stream, pair ids); ``copy.deepcopy`` is independent."""
    import copy

    t = TrajectoryPerturbation(sigma_schedule=LinearSigma(0.3, 0.03, 10), seed=0)
    t.draw_noise(torch.Size([2, H, A]), 1, "cpu", torch.float32)
    c = t.clone()
    t.step_schedule()
    assert int(c.update_idx) == 1 and float(c.sigma) == pytest.approx(float(t.sigma)) and float(c.sigma) < 0.3
    with t.disabled():
        assert not c.enabled
    assert c.enabled and c.generator is t.generator
    d = copy.deepcopy(t)
    # the same state, then its own way
    torch.testing.assert_close(d.draw_noise(torch.Size([2, H, A]), 1, "cpu", torch.float32),
                               t.draw_noise(torch.Size([2, H, A]), 1, "cpu", torch.float32))
    d.step_schedule()
    d.set_enabled(False)
    assert int(t.update_idx) == 1 and t.enabled and d.generator is not t.generator


def test_the_handle_steers_the_env_after_torchrl_clones_it():
    pert = TrajectoryPerturbation(sigma_schedule=LinearSigma(0.3, 0.03, 2), seed=0)
    env = make_env(Compose(ActionScaling(loc=0.0, scale=1.0), pert), batch_size=(2,))
    env = TransformedEnv(env, StepCounter())  # TorchRL flattens the nesting and clones the transforms
    inner = next(t for t in env.transform if isinstance(t, TrajectoryPerturbation))
    assert inner is not pert
    pert.step_schedule()
    pert.step_schedule()
    assert float(inner.sigma) == pytest.approx(0.03)
    policy = ToyChunkPolicy(A, H, A)
    with pert.disabled():
        rollout = env.rollout(2, policy, break_when_any_done=False)
    assert (rollout["next", "action_noise"] == 0).all()
    assert (env.rollout(2, policy, break_when_any_done=False)["next", "action_noise"] != 0).any()


def test_in_a_replay_buffer_it_is_refused_not_applied_to_stored_chunks():
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    rb = ReplayBuffer(storage=LazyTensorStorage(8), transform=TrajectoryPerturbation(sigma=0.1, seed=0))
    chunk = torch.zeros(2, 4, 2)
    with pytest.raises(RuntimeError, match="not in an env.*ReplayBuffer's extend"):
        rb.extend(TensorDict(action=chunk, batch_size=[2]))
    assert len(rb) == 0  # nothing was written with fresh noise on it


def test_mirrored_odd_batch_errors():
    env = make_env(TrajectoryPerturbation(sigma=0.3, mirrored=True), (3,))
    with pytest.raises(ValueError, match="even"):
        env.reset()


def test_poly_smoothing_output_is_polynomial():
    degree = 2
    t = TrajectoryPerturbation(sigma=0.2, smoothing="poly", degree=degree, low=-10, high=10, seed=0)
    tau = torch.randn(5, H, A)
    _, perturbed, executed = t.perturb(tau, 1)
    s = torch.linspace(-1, 1, H, dtype=torch.float64)
    V = torch.stack([s**k for k in range(degree + 1)], -1).expand(5, H, degree + 1)
    coef = torch.linalg.lstsq(V, executed.double()).solution
    torch.testing.assert_close(V @ coef, executed.double(), atol=1e-5, rtol=0)
    # it is the least-squares fit of τ+ε
    coef_p = torch.linalg.lstsq(V, perturbed.double()).solution
    torch.testing.assert_close(executed.double(), V @ coef_p, atol=1e-5, rtol=0)
    # a degree-2 polynomial is left unchanged
    P = t.projection(H)
    poly = (V[0] @ torch.randn(degree + 1, A, dtype=torch.float64)).float()
    torch.testing.assert_close(P @ poly, poly, atol=1e-5, rtol=0)


def test_spline_smoothing_is_projection_and_reproduces_lines():
    t = TrajectoryPerturbation(sigma=0.2, smoothing="spline", num_knots=3, low=-10, high=10)
    P = t.projection(H)
    torch.testing.assert_close(P @ P, P, atol=1e-5, rtol=0)
    assert torch.linalg.matrix_rank(P, atol=1e-4) == 3
    line = torch.linspace(-1, 2, H)[:, None].expand(H, A)
    torch.testing.assert_close(P @ line, line, atol=1e-5, rtol=0)
    env = make_env(t, (2,))
    data = rollout(env, steps=2)
    executed = data["next", "action_executed"]
    torch.testing.assert_close(P @ executed, executed, atol=1e-5, rtol=0)


def test_smoothing_then_clip():
    t = TrajectoryPerturbation(sigma=1.0, smoothing="poly", degree=1, seed=0)
    _, perturbed, executed = t.perturb(torch.zeros(50, H, A), 1)
    assert (executed.abs() <= 1).all()
    torch.testing.assert_close(executed, (t.projection(H) @ perturbed).clamp(-1, 1))


def test_bad_smoothing_config():
    with pytest.raises(ValueError, match="degree"):
        TrajectoryPerturbation(sigma=0.1, smoothing="poly", degree=H).perturb(torch.zeros(1, H, A), 1)
    with pytest.raises(ValueError, match="smoothing"):
        TrajectoryPerturbation(sigma=0.1, smoothing="bezier")


def test_disabled_zero_noise():
    t = TrajectoryPerturbation(sigma=0.3, seed=0)
    env = make_env(t, (4,))
    with t.disabled():
        data = rollout(env, steps=3)
    assert (data["next", "action_noise"] == 0).all()
    torch.testing.assert_close(data["next", "action_executed"], data["action"].clamp(-1, 1))
    assert t.enabled
    t.set_enabled(False)
    data = rollout(env, steps=2)
    assert (data["next", "action_noise"] == 0).all()
    t.set_enabled(True)
    assert torch.count_nonzero(rollout(env, steps=2)["next", "action_noise"]) > 0
    off = TrajectoryPerturbation(sigma=0.3, enabled=False)
    assert not off.enabled


def test_a_deterministic_exploration_type_runs_the_chunk_as_is():
    # TorchRL's convention (AdditiveGaussianModule): noise only under RANDOM / no exploration type
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    seeded = TrajectoryPerturbation(sigma=0.3, seed=0)
    env = make_env(seeded, (4,))
    for kind in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN):
        with set_exploration_type(kind):
            assert not seeded.perturbing
            data = rollout(env, steps=2)
        assert (data["next", "action_noise"] == 0).all()
        torch.testing.assert_close(data["next", "action_executed"], data["action"].clamp(-1, 1))
    with set_exploration_type(ExplorationType.RANDOM):
        after = rollout(env, steps=2)["next", "action_noise"]
    # the deterministic rollouts drew nothing: the noise is the one a fresh seeded run draws first
    fresh = rollout(make_env(TrajectoryPerturbation(sigma=0.3, seed=0), (4,)), steps=2)["next", "action_noise"]
    assert torch.count_nonzero(after) > 0 and torch.equal(after, fresh)
    seeded.eval()  # the train / eval mode is not what switches it off
    assert seeded.perturbing


@pytest.mark.parametrize("sigma", [0.0, -0.1, float("nan"), float("inf")])
def test_bad_sigma(sigma):
    with pytest.raises(ValueError, match="sigma"):
        TrajectoryPerturbation(sigma=sigma)


def test_sigma_arguments():
    with pytest.raises(ValueError, match="exactly one"):
        TrajectoryPerturbation()
    with pytest.raises(ValueError, match="exactly one"):
        TrajectoryPerturbation(sigma=0.1, sigma_schedule=LinearSigma(0.3, 0.03, 10))
    t = TrajectoryPerturbation(sigma=0.1)
    t.sigma = 0.05
    assert float(t.sigma) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="sigma"):
        t.sigma = 0.0
    decaying = TrajectoryPerturbation(sigma_schedule=lambda k: 0.1 - 0.05 * k)
    assert decaying.step_schedule() == pytest.approx(0.05)
    with pytest.raises(ValueError, match="sigma"):
        decaying.step_schedule()  # the schedule reached 0
    with pytest.raises(ValueError):
        LinearSigma(0.3, 0.0, 10)
    with pytest.raises(ValueError):
        LinearSigma(0.3, 0.03, 0)


def test_schedule_values_and_state_dict():
    sched = LinearSigma(0.3, 0.03, 2500)
    assert sched(0) == pytest.approx(0.3)
    assert sched(1250) == pytest.approx(0.165)
    assert sched(2500) == pytest.approx(0.03)
    assert sched(5000) == pytest.approx(0.03)
    t = TrajectoryPerturbation(sigma_schedule=LinearSigma(0.3, 0.03, 4))
    values = [float(t.sigma)] + [t.step_schedule() for _ in range(5)]
    assert values == pytest.approx([0.3, 0.2325, 0.165, 0.0975, 0.03, 0.03])
    assert "sigma" in dict(t.named_buffers()) and int(t.update_idx) == 5
    t2 = TrajectoryPerturbation(sigma_schedule=LinearSigma(0.3, 0.03, 4))
    t2.load_state_dict(t.state_dict())
    assert float(t2.sigma) == pytest.approx(0.03) and int(t2.update_idx) == 5
    # any callable works
    t3 = TrajectoryPerturbation(sigma_schedule=lambda k: 0.1 / (1 + k))
    assert t3.step_schedule() == pytest.approx(0.05)
    # piecewise constant: one sigma per update, the last held; a checkpoint resumes it
    t5 = TrajectoryPerturbation(sigma_schedule=StepwiseSigma([0.02, 0.01, 0.005]))
    assert [float(t5.sigma)] + [t5.step_schedule() for _ in range(3)] == pytest.approx([0.02, 0.01, 0.005, 0.005])
    t6 = TrajectoryPerturbation(sigma_schedule=StepwiseSigma([0.02, 0.01, 0.005]))
    t6.load_state_dict(t5.state_dict())
    assert float(t6.sigma) == pytest.approx(0.005) and int(t6.update_idx) == 3
    for bad in ([], [0.01, 0.0], [float("nan")], 0.01, ["x"]):
        with pytest.raises(ValueError, match="StepwiseSigma"):
            StepwiseSigma(bad)
    # constant sigma: only update_idx moves
    t4 = TrajectoryPerturbation(sigma=0.03)
    assert t4.step_schedule() == pytest.approx(0.03) and int(t4.update_idx) == 1


def test_a_transformed_env_state_dict_resumes_the_noise_stream():
    t = TrajectoryPerturbation(sigma=0.2, seed=3)
    env = make_env(t, (2,))
    rollout(env, steps=2)
    state = env.state_dict()  # what a TorchRL checkpoint of the env holds
    after = rollout(env, steps=2)["next", "action_noise"]
    t2 = TrajectoryPerturbation(sigma=0.2, seed=99).set_enabled(False)
    env2 = make_env(t2, (2,))
    env2.load_state_dict(state)
    assert t2.enabled and t2._seed == 3
    torch.testing.assert_close(rollout(env2, steps=2)["next", "action_noise"], after)
    # a state saved before the extra state (the buffers only) still loads, leaving the stream alone
    old = {k: v for k, v in t.state_dict().items() if not k.endswith("_extra_state")}
    t3 = TrajectoryPerturbation(sigma=0.1, seed=5)
    t3.load_state_dict(old)
    assert float(t3.sigma) == pytest.approx(0.2) and t3._seed == 5


def test_seeded_reproducible():
    def run(seed):
        env = make_env(TrajectoryPerturbation(sigma=0.2, seed=seed), (2,))
        return rollout(env, steps=3)["next", "action_noise"]

    torch.testing.assert_close(run(5), run(5))
    assert not torch.equal(run(5), run(6))
    t = TrajectoryPerturbation(sigma=0.2, generator=torch.Generator().manual_seed(1))
    a = t.draw_noise(torch.Size([3, H, A]), 1, "cpu", torch.float32)
    t.set_seed(1)
    b = t.draw_noise(torch.Size([3, H, A]), 1, "cpu", torch.float32)
    torch.testing.assert_close(a, b)


def test_serial_env():
    t = TrajectoryPerturbation(sigma=0.2, seed=0, mirrored=True)
    make = functools.partial(ToyChunkEnv, chunk_size=H, action_dim=A)
    env = TransformedEnv(SerialEnv(2, make), Compose(ActionScaling(loc=0.0, scale=1.0), t))
    check_env_specs(env)
    data = rollout(env, steps=3)
    eps = data["next", "action_noise"]
    torch.testing.assert_close(eps[0], -eps[1])
    torch.testing.assert_close(
        data["next", "action_executed"], (data["action"] + eps).clamp(-1, 1)
    )
    env.close()


def test_parallel_env():
    make = functools.partial(ToyChunkEnv, chunk_size=H, action_dim=A)
    env = TransformedEnv(
        ParallelEnv(2, make, mp_start_method="fork"), TrajectoryPerturbation(sigma=0.2, seed=0)
    )
    try:
        check_env_specs(env)
        data = rollout(env, steps=3)
        torch.testing.assert_close(
            data["next", "action_executed"],
            (data["action"] + data["next", "action_noise"]).clamp(-1, 1),
        )
    finally:
        env.close()


def test_nested_keys_and_missing_action():
    t = TrajectoryPerturbation(
        sigma=0.1,
        seed=0,
        noise_key=("oes", "noise"),
        perturbed_key=("oes", "perturbed"),
        executed_key=("oes", "executed"),
    )
    env = make_env(t, (2,))
    check_env_specs(env)
    data = rollout(env, steps=2)
    torch.testing.assert_close(
        data["next", "oes", "executed"], (data["action"] + data["next", "oes", "noise"]).clamp(-1, 1)
    )
    with pytest.raises(KeyError, match="action"):
        t._inv_call(TensorDict({}, batch_size=[2]))


@pytest.mark.filterwarnings("ignore:Nested TransformedEnvs")
def test_dynamic_chunk_spec_errors():
    from torchrl.envs.transforms import MultiAction

    base = TransformedEnv(ToyChunkEnv(chunk_size=None, action_dim=A), MultiAction())
    with pytest.raises(ValueError, match="fixed chunk"):
        TransformedEnv(base, TrajectoryPerturbation(sigma=0.1)).observation_spec


@pytest.mark.filterwarnings("ignore:Nested TransformedEnvs")
def test_with_chunked_action_in_the_stack():
    """Per-step base env chunked by ChunkedAction (the ManiSkill stack): the chunk is executed
    step by step by ChunkedAction's inverse, which replaces "next" -- the records must survive."""
    base = ToyChunkEnv(batch_size=(3,), chunk_size=None, action_dim=A, radius=1e-6, max_chunks=100)
    ran = []
    base_step = base._step

    def spy(tensordict):
        ran.append(tensordict["action"].clone())
        return base_step(tensordict)

    base._step = spy
    t = TrajectoryPerturbation(sigma=0.2, seed=0)
    env = TransformedEnv(
        TransformedEnv(base, ChunkedAction(H)), Compose(ActionScaling(loc=0.0, scale=0.5), t)
    )
    check_env_specs(env)
    ran.clear()
    data = rollout(env, steps=2)
    executed = data["next", "action_executed"]
    torch.testing.assert_close(executed, (data["action"] + data["next", "action_noise"]).clamp(-1, 1))
    torch.testing.assert_close(torch.stack(ran, 1).view(3, 2, H, A), 0.5 * executed)
    assert not executed.requires_grad


@pytest.mark.parametrize("batch_size", [(), (1,), (2,)])
def test_episode_ending_inside_a_chunk_keeps_its_own_records(batch_size):
    """ChunkedAction skips the outer step when every env is done inside the chunk: the last
    chunk's records must still be its own (not the previous chunk's)."""
    # per-step env truncated after H + 2 actions: the second chunk ends after 2 of its H actions
    base = ToyChunkEnv(batch_size=batch_size, chunk_size=None, action_dim=A, radius=1e-6, max_chunks=H + 2)
    t = TrajectoryPerturbation(sigma=0.2, seed=0)
    env = TransformedEnv(TransformedEnv(base, ChunkedAction(H)), Compose(ActionScaling(loc=0.0, scale=0.5), t))
    policy = ToyChunkPolicy(A, H, A, generator=torch.Generator().manual_seed(0))
    data = env.rollout(5, policy, break_when_any_done=True)
    assert data.shape[-1] == 2 and data["next", "done"][..., -1, :].all()
    noise = data["next", "action_noise"]
    torch.testing.assert_close(data["next", "action_perturbed"], data["action"] + noise)
    torch.testing.assert_close(data["next", "action_executed"], (data["action"] + noise).clamp(-1, 1))
    assert not torch.equal(noise[..., 1, :, :], noise[..., 0, :, :])
    # the root copies stay the previous step's records (zeros right after the reset)
    assert data["action_noise"][..., 0, :, :].abs().sum() == 0
    torch.testing.assert_close(data["action_noise"][..., 1, :, :], noise[..., 0, :, :])
