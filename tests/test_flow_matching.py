"""Tests for the flow-matching actor (``torchrl_oes.modules``) and its BC loss."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torch import nn

from torchrl_oes.modules import (
    DiTVelocityNet,
    fit_normalization,
    FlowMatchingActor,
    make_flow_actor,
    MLPVelocityNet,
)
from torchrl_oes.objectives import FlowMatchingBCLoss

OBS, ACT, H = 3, 2, 4


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # Tiny nets on shared cores: one thread is faster and leaves the other core free.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _actor(net: str = "mlp", **kwargs) -> FlowMatchingActor:
    net_kwargs = {"hidden": 32, "depth": 2} if net == "mlp" else {"width": 16, "num_heads": 2}
    return make_flow_actor(OBS, ACT, H, net=net, num_steps=4, **net_kwargs, **kwargs)


def _randomize(module: nn.Module, std: float = 0.2) -> None:
    # DiT starts at v = 0 (adaLN-Zero): make the flow non-trivial before comparing outputs.
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(0.0, std)


def _td(*batch: int) -> TensorDict:
    return TensorDict(observation=torch.randn(*batch, OBS), batch_size=list(batch))


# ----------------------------------------------------------------------------- the method


def test_two_modes_are_both_sampled():
    """Flow matching keeps both modes of a bimodal demo set instead of averaging them."""
    torch.manual_seed(0)
    actor = make_flow_actor(OBS, ACT, H, hidden=128, depth=2, num_steps=10)
    n = 256
    obs = torch.ones(n, OBS)
    sign = torch.where(torch.arange(n) % 2 == 0, 1.0, -1.0)
    demos = (0.8 * sign).reshape(n, 1, 1).expand(n, H, ACT).clone()
    fit_normalization(actor, obs, demos)
    loss_fn = FlowMatchingBCLoss(actor)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=2e-3)
    for _ in range(500):
        idx = torch.randint(0, n, (256,))
        loss = loss_fn(TensorDict(observation=obs[idx], action=demos[idx], batch_size=[256]))
        optim.zero_grad()
        loss["loss_flow"].backward()
        optim.step()

    with torch.no_grad():
        td = actor(
            TensorDict(observation=torch.ones(200, OBS), batch_size=[200]),
            generator=torch.Generator().manual_seed(1),
        )
    mean = actor.unnormalize_action(td["action"]).mean((-2, -1))
    upper, lower = (mean > 0.6).float().mean(), (mean < -0.6).float().mean()
    between = (mean.abs() < 0.6).float().mean()
    assert upper >= 0.2 and lower >= 0.2, (upper, lower)
    assert between <= 0.1, between


# ----------------------------------------------------------------------------- regenerate


@pytest.mark.parametrize("batch", [(5,), (3, 2), ()])
@pytest.mark.parametrize("integrator", ["euler", "midpoint"])
def test_regenerate_bit_identical_and_grads_only_to_action_expert(batch, integrator):
    torch.manual_seed(0)
    encoder = nn.Sequential(nn.Linear(OBS, 8), nn.Tanh())
    actor = FlowMatchingActor(
        MLPVelocityNet(8, ACT, H, hidden=32, depth=2),
        obs_dim=OBS,
        action_dim=ACT,
        chunk_size=H,
        num_steps=4,
        integrator=integrator,
        encoder=encoder,
        obs_loc=0.1,
        obs_scale=2.0,
        action_loc=torch.tensor([0.5, -0.5]),
        action_scale=torch.tensor([2.0, 0.5]),
    )
    assert all(not p.requires_grad for p in encoder.parameters())
    td = _td(*batch)
    with torch.no_grad():  # as in a collector
        actor(td)
    assert td["action"].shape == (*batch, H, ACT)
    assert td["flow_noise"].shape == (*batch, H, ACT)
    assert not td["action"].requires_grad

    chunk = actor.regenerate(td)
    assert torch.equal(chunk, td["action"])
    assert chunk.requires_grad
    chunk.square().sum().backward()
    for p in actor.action_expert.parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0
    for p in encoder.parameters():
        assert p.grad is None
    # encoder stays in eval mode when the actor is put in train mode
    actor.train()
    assert actor.training and not encoder.training


def test_regenerate_on_a_resampled_batch_matches_to_rounding():
    """Rows regenerated in another batch (as a loss would) agree to float rounding, not bitwise."""
    torch.manual_seed(0)
    actor = _actor()
    td = _td(8, 3)
    with torch.no_grad():
        actor(td)
    sub = td.reshape(-1)[torch.tensor([5, 0, 17, 9])]
    torch.testing.assert_close(actor.regenerate(sub), sub["action"], rtol=1e-5, atol=1e-6)


def test_regenerate_with_grad_forward_and_nested_keys():
    actor = _actor(
        in_keys=[("agent", "obs")], action_key=("agent", "chunk"), noise_key=("agent", "z")
    )
    td = TensorDict({("agent", "obs"): torch.randn(4, 2, OBS)}, batch_size=[4, 2])
    actor(td)  # forward with grad enabled, too
    assert td["agent", "chunk"].shape == (4, 2, H, ACT)
    assert torch.equal(actor.regenerate(td), td["agent", "chunk"])
    assert actor.out_keys == [("agent", "chunk"), ("agent", "z")]


def test_regenerate_explicit_noise_and_generator_seeding():
    actor = _actor()
    td1 = actor(_td(3), generator=torch.Generator().manual_seed(7))
    td2 = actor(td1.select("observation").clone(), generator=torch.Generator().manual_seed(7))
    assert torch.equal(td1["flow_noise"], td2["flow_noise"])
    actor.generator = torch.Generator().manual_seed(7)
    td3 = actor(td1.select("observation").clone())
    assert torch.equal(td1["flow_noise"], td3["flow_noise"])
    z = torch.randn(3, H, ACT)
    assert not torch.equal(actor.regenerate(td1, noise=z), td1["action"])


def test_several_in_keys_are_concatenated():
    actor = make_flow_actor(OBS + 2, ACT, H, hidden=16, depth=1, in_keys=["a", "b"])
    td = TensorDict(a=torch.randn(4, OBS), b=torch.randn(4, 2), batch_size=[4])
    actor(td)
    assert torch.equal(actor.regenerate(td), td["action"])
    # the BC loss maps a list of renamed keys onto them in order (the same loss as unrenamed)
    data = TensorDict(a=td["a"], b=td["b"], action=td["action"], batch_size=[4])
    renamed = TensorDict(x=td["a"], y=td["b"], action=td["action"], batch_size=[4])
    loss = FlowMatchingBCLoss(actor)
    torch.manual_seed(0)
    expected = loss(data)["loss_flow"]
    loss.set_keys(observation=["x", "y"])
    assert loss.in_keys == ["x", "y", "action"]
    torch.manual_seed(0)
    torch.testing.assert_close(loss(renamed)["loss_flow"], expected)
    loss.set_keys(observation=["x"])
    with pytest.raises(ValueError, match=r"observation keys \['x'\] do not match the actor's in_keys"):
        loss(renamed)


def test_image_shaped_observation_with_encoder():
    encoder = nn.Sequential(nn.Conv2d(3, 4, 3, stride=2), nn.Flatten(), nn.LazyLinear(6))
    encoder(torch.zeros(1, 3, 8, 8))  # materialize the lazy layer
    actor = make_flow_actor((3, 8, 8), ACT, H, feature_dim=6, encoder=encoder, hidden=16)
    td = TensorDict(observation=torch.rand(2, 5, 3, 8, 8), batch_size=[2, 5])
    actor(td)
    assert td["action"].shape == (2, 5, H, ACT)
    assert torch.equal(actor.regenerate(td), td["action"])
    with pytest.raises(ValueError, match=r"event shape \(3, 4, 8\), expected obs shape \(3, 8, 8\)"):
        actor(TensorDict(observation=torch.rand(2, 3, 4, 8), batch_size=[2]))


def test_dit_velocity_net_in_actor():
    torch.manual_seed(0)
    actor = _actor("dit")
    assert isinstance(actor.action_expert, DiTVelocityNet)
    _randomize(actor.action_expert)
    td = _td(3, 2)
    with torch.no_grad():
        actor(td)
    assert td["action"].shape == (3, 2, H, ACT)
    assert not torch.allclose(td["action"], td["flow_noise"])  # the flow moved z
    chunk = actor.regenerate(td)
    assert torch.equal(chunk, td["action"])
    chunk.sum().backward()
    assert all(p.grad is not None for p in actor.action_expert.parameters())


def test_dit_takes_a_float_mlp_ratio_and_saves_it(tmp_path):
    # DiT's own convention (mlp_ratio=4.0); an int ratio builds the same layers as before
    net = DiTVelocityNet(8, ACT, H, width=32, num_heads=2, mlp_ratio=2.5)
    assert net.blocks[0].mlp[0].out_features == 80 and net.config["mlp_ratio"] == 2.5
    assert DiTVelocityNet(8, ACT, H, width=32, num_heads=2, mlp_ratio=4.0).config["mlp_ratio"] == 4
    actor = FlowMatchingActor(net, obs_dim=8, action_dim=ACT, chunk_size=H)
    path = tmp_path / "dit.pt"
    actor.save_checkpoint(path)
    loaded = FlowMatchingActor.load_checkpoint(path)
    assert loaded.action_expert.blocks[0].mlp[0].out_features == 80
    with pytest.raises(ValueError, match="mlp_ratio=0.01 gives a hidden MLP width"):
        DiTVelocityNet(8, ACT, H, width=32, num_heads=2, mlp_ratio=0.01)
    with pytest.raises(TypeError):  # the sizes after chunk_size are keyword-only
        DiTVelocityNet(8, ACT, H, 32)


# ----------------------------------------------------------------------------- exploration


def test_deterministic_uses_zero_latent():
    actor = _actor()
    for mode in (InteractionType.DETERMINISTIC, InteractionType.MODE, InteractionType.MEAN):
        with set_interaction_type(mode):
            td1, td2 = actor(_td(4)), None
            td2 = actor(td1.select("observation").clone())
        assert torch.equal(td1["flow_noise"], torch.zeros(4, H, ACT))
        assert torch.equal(td1["action"], td2["action"])
        assert torch.equal(actor.regenerate(td1), td1["action"])
    for mode in (InteractionType.RANDOM, None):
        with set_interaction_type(mode):
            td = actor(_td(4))
        assert td["flow_noise"].abs().sum() > 0


def test_checkpoint_keeps_the_saved_dtype(tmp_path):
    actor = _actor().double()
    actor.save_checkpoint(tmp_path / "a.pt")
    loaded = FlowMatchingActor.load_checkpoint(tmp_path / "a.pt")
    assert all(p.dtype == torch.float64 for p in loaded.parameters())
    for k, v in actor.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k  # exactly, not through float32
    assert [p.requires_grad for p in loaded.parameters()] == [p.requires_grad for p in actor.parameters()]


def test_regenerate_names_a_latent_of_the_wrong_dtype():
    actor = _actor()
    td = actor(_td(3))
    with pytest.raises(ValueError, match="noise 'flow_noise' is torch.float64 on cpu, the actor is torch.float32"):
        actor.regenerate(td.set("flow_noise", td["flow_noise"].double()))


def test_mirror_noise_pairs_rows():
    actor = _actor(mirror_noise=True)
    z = actor(_td(6))["flow_noise"]
    assert torch.equal(z[0::2], z[1::2])
    assert not torch.equal(z[0], z[2])
    z = actor(_td(4, 3))["flow_noise"].reshape(12, H, ACT)  # rows 2i, 2i + 1 of the flattened batch,
    assert torch.equal(z[0::2], z[1::2])  # the rows TrajectoryPerturbation(mirrored=True) pairs
    assert not torch.equal(z[0], z[2])
    z = actor(_td(5))["flow_noise"]  # odd: the last row has its own z
    assert torch.equal(z[0:4:2], z[1:4:2]) and not torch.equal(z[4], z[3])
    assert actor(_td())["flow_noise"].shape == (H, ACT)
    assert not torch.equal(*_actor()(_td(2))["flow_noise"])


# ----------------------------------------------------------------------------- normalization


def test_normalization_round_trip_and_fit():
    torch.manual_seed(0)
    actor = _actor()
    actions = torch.rand(50, H, ACT) * torch.tensor([4.0, 0.0]) + torch.tensor([-1.0, 0.3])
    obs = torch.randn(50, OBS) * torch.tensor([2.0, 1.0, 0.0]) + 5.0
    fit_normalization(actor, obs, actions)
    norm = actor.normalize_action(actions)
    assert torch.allclose(norm[..., 0].min(), torch.tensor(-1.0)) and torch.allclose(
        norm[..., 0].max(), torch.tensor(1.0)
    )
    assert actor.action_scale[1] == pytest.approx(1e-3)  # constant dim: floored scale
    assert torch.allclose(norm[..., 1], torch.zeros(()))
    assert torch.allclose(actor.unnormalize_action(norm), actions, atol=1e-6)
    assert torch.allclose(actor.obs_loc, obs.mean(0))
    assert actor.obs_scale[2] == 1.0  # constant obs feature: centred, not amplified
    assert torch.allclose(actor.normalize_obs(obs).std(0, unbiased=False)[:2], torch.ones(2), atol=1e-5)
    assert {"obs_loc", "obs_scale", "action_loc", "action_scale"} <= set(actor.state_dict())


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    for net in ("mlp", "dit"):
        actor = _actor(net, integrator="midpoint", in_keys=[("obs", "state")])
        _randomize(actor.action_expert)
        fit_normalization(actor, torch.randn(20, OBS), torch.randn(20, H, ACT))
        path = tmp_path / f"{net}.pt"
        actor.save_checkpoint(path, extra={"step": 3, "note": net})
        loaded = FlowMatchingActor.load_checkpoint(path)
        assert type(loaded.action_expert) is type(actor.action_expert)
        assert loaded.checkpoint_extra == {"step": 3, "note": net}
        assert loaded.get_config() == actor.get_config()
        td = TensorDict({("obs", "state"): torch.randn(4, OBS)}, batch_size=[4])
        actor(td)
        assert torch.equal(loaded.regenerate(td), td["action"])
        assert torch.equal(loaded.action_scale, actor.action_scale)


def test_checkpoint_needs_encoder_and_custom_net(tmp_path):
    encoder = nn.Linear(OBS, OBS)
    actor = make_flow_actor(OBS, ACT, H, hidden=16, depth=1, encoder=encoder)
    actor.save_checkpoint(tmp_path / "a.pt")
    with pytest.raises(ValueError, match="saved with an encoder"):
        FlowMatchingActor.load_checkpoint(tmp_path / "a.pt")
    loaded = FlowMatchingActor.load_checkpoint(tmp_path / "a.pt", encoder=nn.Linear(OBS, OBS))
    assert torch.equal(loaded.encoder.weight, encoder.weight)

    class Custom(nn.Module):
        def __init__(self):
            super().__init__()
            self.w = nn.Parameter(torch.ones(()))

        def forward(self, a_t, t, obs_feat):
            return -self.w * a_t

    actor = FlowMatchingActor(Custom(), obs_dim=OBS, action_dim=ACT, chunk_size=H)
    with torch.no_grad():
        actor.action_expert.w.fill_(3.0)  # trained away from Custom()'s initial 1.0
    actor.save_checkpoint(tmp_path / "c.pt")
    with pytest.raises(ValueError, match="custom velocity network"):
        FlowMatchingActor.load_checkpoint(tmp_path / "c.pt")
    loaded = FlowMatchingActor.load_checkpoint(tmp_path / "c.pt", velocity_network=Custom())
    assert float(loaded.action_expert.w.detach()) == 3.0  # the saved weights, in the given network


# ----------------------------------------------------------------------------- bad input


def test_bad_inputs_name_the_problem():
    actor = _actor()
    with pytest.raises(ValueError, match=r"last dim 5, expected obs_dim=3"):
        actor(TensorDict(observation=torch.randn(2, 5), batch_size=[2]))
    obs = torch.randn(2, OBS)
    obs[1, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        actor(TensorDict(observation=obs, batch_size=[2]))
    obs[1, 0] = float("inf")
    with pytest.raises(ValueError, match="NaN or inf"):
        actor.regenerate(TensorDict(observation=obs, flow_noise=torch.zeros(2, H, ACT), batch_size=[2]))
    with pytest.raises(KeyError, match="missing observation key 'observation'"):
        actor(TensorDict(obs=torch.randn(2, OBS), batch_size=[2]))
    td = actor(_td(2))
    td["flow_noise"] = torch.zeros(2, H + 1, ACT)
    with pytest.raises(ValueError, match=r"noise 'flow_noise' has shape \(2, 5, 2\), expected \(2, 4, 2\)"):
        actor.regenerate(td)
    del td["flow_noise"]
    with pytest.raises(KeyError, match="missing noise key 'flow_noise'"):
        actor.regenerate(td)
    with pytest.raises(ValueError, match="integrator"):
        _actor(integrator="rk4")
    # an explicit noise= of the wrong shape is named as the argument, not as the td's entry
    td = actor(_td(2))
    with pytest.raises(ValueError, match=r"the noise argument has shape \(2, 4, 3\)"):
        actor.regenerate(td, noise=torch.zeros(2, H, ACT + 1))
    # a loss reading renamed observation keys names the entry it read
    loss = FlowMatchingBCLoss(actor)
    loss.set_keys(observation="state")
    with pytest.raises(ValueError, match=r"observation 'state' has last dim 5"):
        loss(TensorDict(state=torch.randn(2, 5), action=torch.zeros(2, H, ACT), batch_size=[2]))


@pytest.mark.parametrize("net", ["mlp", "dit"])
def test_an_empty_batch_gives_empty_chunks(net):
    actor = _actor(net)
    td = actor(_td(0))
    assert td["action"].shape == (0, H, ACT) and td["flow_noise"].shape == (0, H, ACT)
    assert actor.regenerate(td).shape == (0, H, ACT)
    data = TensorDict(observation=torch.randn(0, OBS), action=torch.zeros(0, H, ACT), batch_size=[0])
    loss = FlowMatchingBCLoss(actor)(data)["loss_flow"]  # no reshape error on zero rows
    assert loss.shape == () and torch.isnan(loss)  # the mean over no targets, as torch's mean gives


# ----------------------------------------------------------------------------- BC loss


def _bc_data(batch: int = 6) -> TensorDict:
    pad = torch.zeros(batch, H, dtype=torch.bool)
    pad[:, -1] = True
    pad[0, 1:] = True
    return TensorDict(
        {
            ("data", "obs"): torch.randn(batch, OBS),
            ("data", "chunk"): torch.randn(batch, H, ACT),
            ("data", "pad"): pad,
        },
        batch_size=[batch],
    )


def test_bc_loss_nested_keys_and_padding():
    actor = _actor()
    encoder_free = [p for p in actor.parameters() if p.requires_grad]
    loss_fn = FlowMatchingBCLoss(actor)
    loss_fn.set_keys(observation=("data", "obs"), action=("data", "chunk"), action_is_pad=("data", "pad"))
    assert loss_fn.in_keys == [("data", "obs"), ("data", "chunk")]  # the pad mask is optional
    unpadded = _bc_data().exclude(("data", "pad"))
    assert torch.isfinite(loss_fn(unpadded.select(*loss_fn.in_keys))["loss_flow"])
    td = _bc_data()
    torch.manual_seed(1)
    loss = loss_fn(td)["loss_flow"]
    assert loss.shape == () and torch.isfinite(loss)

    # padded targets do not contribute, even NaN ones
    changed = td.clone()
    changed["data", "chunk"][td["data", "pad"]] = float("nan")
    torch.manual_seed(1)
    loss_changed = loss_fn(changed)["loss_flow"]
    assert torch.equal(loss, loss_changed)
    loss_changed.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in encoder_free)

    # ... while a valid target does
    changed = td.clone()
    changed["data", "chunk"][0, 0] += 1.0
    torch.manual_seed(1)
    assert not torch.equal(loss, loss_fn(changed)["loss_flow"])

    # without the mask every step counts
    torch.manual_seed(1)
    assert not torch.equal(loss, loss_fn(td.exclude(("data", "pad")))["loss_flow"])


def test_bc_loss_reduction_none_and_collector_mask():
    actor = _actor()
    loss_fn = FlowMatchingBCLoss(actor, reduction="none")
    td = _bc_data().rename_key_(("data", "obs"), "observation")
    td.rename_key_(("data", "chunk"), "action")
    td.rename_key_(("data", "pad"), "action_is_pad")
    per_step = loss_fn(td)["loss_flow"]
    assert per_step.shape == (6, H)
    assert (per_step[td["action_is_pad"]] == 0).all() and (per_step[~td["action_is_pad"]] > 0).all()

    loss_fn = FlowMatchingBCLoss(actor)
    td["collector", "mask"] = torch.tensor([True, True, True, False, False, False])
    torch.manual_seed(2)
    masked = loss_fn(td)["loss_flow"]
    torch.manual_seed(2)
    full = loss_fn(td.exclude("collector"))["loss_flow"]
    assert not torch.equal(masked, full)


def test_bc_loss_rows_masked_by_the_collector_mask_may_hold_nan():
    """Rows outside ``("collector", "mask")`` are dropped by the reduction; a NaN target or
    observation there must reach neither the loss nor, through 0 * NaN, the gradients."""
    actor = _actor()
    td = TensorDict(observation=torch.randn(8, OBS), action=torch.randn(8, H, ACT), batch_size=[8])
    td["collector", "mask"] = torch.tensor([True] * 6 + [False] * 2).unsqueeze(-1)
    torch.manual_seed(3)
    clean = FlowMatchingBCLoss(actor)(td.clone())["loss_flow"]
    td["action"][-2:] = float("nan")
    td["observation"][-1] = float("nan")
    torch.manual_seed(3)
    loss = FlowMatchingBCLoss(actor)(td)["loss_flow"]
    loss.backward()
    assert torch.isfinite(loss) and torch.equal(loss, clean)
    assert all(torch.isfinite(p.grad).all() for p in actor.action_expert.parameters())


def test_bc_loss_normalizes_targets():
    """With ``normalize_targets=True`` (default) env-unit targets are mapped with the actor's buffers."""
    actor = _actor(action_loc=torch.tensor([3.0, -2.0]), action_scale=torch.tensor([2.0, 4.0]))
    env_chunk = torch.randn(5, H, ACT) * actor.action_scale + actor.action_loc
    td = TensorDict(observation=torch.randn(5, OBS), action=env_chunk, batch_size=[5])
    torch.manual_seed(3)
    a = FlowMatchingBCLoss(actor)(td)["loss_flow"]
    torch.manual_seed(3)
    td_norm = td.clone().set("action", actor.normalize_action(env_chunk))
    b = FlowMatchingBCLoss(actor, normalize_targets=False)(td_norm)["loss_flow"]
    torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match=r"expected \(5, 4, 2\)"):
        FlowMatchingBCLoss(actor)(td.set("action", torch.randn(5, H, ACT + 1)))


def test_bc_loss_gradients_reach_only_the_action_expert():
    encoder = nn.Linear(OBS, 5)
    actor = make_flow_actor(OBS, ACT, H, feature_dim=5, encoder=encoder, hidden=16, depth=1)
    loss_fn = FlowMatchingBCLoss(actor)
    td = TensorDict(observation=torch.randn(4, 2, OBS), action=torch.randn(4, 2, H, ACT), batch_size=[4, 2])
    loss_fn(td)["loss_flow"].backward()
    trainable = [v for k, v in loss_fn.actor_network_params.items(True, True) if v.requires_grad]
    assert trainable and all(v.grad is not None for v in trainable)
    assert encoder.weight.grad is None and not loss_fn.actor_network_params["encoder", "weight"].requires_grad
    assert not math.isnan(loss_fn(td)["loss_flow"].item())


@pytest.mark.parametrize("net", ["mlp", "dit"])
def test_regenerate_under_autocast_is_the_chunk_forward_made_without_it(net):
    """An AMP training step (torch.autocast) regenerates the collector's chunk exactly: both run with
    autocast off, so the drift Online-ES relies on stays 0 (bf16 matmuls differed by ~0.01-0.04)."""
    encoder = nn.Linear(OBS, OBS)  # a matmul before the velocity net too
    kwargs = dict(hidden=32, depth=1) if net == "mlp" else dict(width=32, num_heads=2, depth=1)
    actor = make_flow_actor(OBS, ACT, H, net=net, num_steps=3, encoder=encoder, **kwargs)
    td = _td(5)
    with torch.no_grad():
        actor(td)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        again = actor.regenerate(td)
        assert torch.is_autocast_enabled("cpu")  # left as it was for the caller's other ops
    assert again.dtype == td["action"].dtype and torch.equal(again, td["action"])
    amp = _td(5)
    with torch.autocast("cpu", dtype=torch.bfloat16), torch.no_grad():
        actor(amp)  # a collector under autocast: the same chunk as without it
    assert amp["action"].dtype == torch.float32 and torch.equal(actor.regenerate(amp), amp["action"])


def test_the_time_embedding_keeps_its_time_signal_in_low_precision():
    from torchrl_oes.modules.flow_matching import sinusoidal_time_embedding as timestep_embedding

    t = torch.rand(64)
    ref = timestep_embedding(t, 32)
    for dtype in (torch.bfloat16, torch.float16):
        low = timestep_embedding(t.to(dtype), 32)
        assert low.dtype == dtype
        # t itself rounds to dtype (t * 1000 then differs by up to ~4 in bf16): compare against the
        # float32 embedding of the rounded t; computed in t's dtype it was off by up to 0.88 (bf16)
        torch.testing.assert_close(low.float(), timestep_embedding(t.to(dtype).float(), 32), atol=1e-2, rtol=0)
    torch.testing.assert_close(ref, timestep_embedding(t.double(), 32).float())
