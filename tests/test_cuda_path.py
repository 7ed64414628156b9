"""The Online-ES pieces on the batched-env path, on each device there is: CPU everywhere, CUDA where
there is a GPU (marked ``cuda``: skipped without one; ``scripts/gpu_check.sh`` runs them there).

They need no simulator: :class:`~torchrl_oes.testing.FakeManiSkillEnv` stands in for ManiSkill's GPU
sim (one env batching ``N`` rows on one device), behind the real :class:`ManiSkillWrapper`, so the
device handling of the wrapper, the chunking, the perturbation transform, the Collector, the sampler,
the loss and the policy runs as on a GPU, without SAPIEN's PhysX GPU library.
"""
from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import TransformedEnv

from torchrl_oes.data import SuccessRatioSampler
from torchrl_oes.envs import ChunkedAction, ManiSkillWrapper
from torchrl_oes.modules import make_flow_actor
from torchrl_oes.objectives import OnlineESLoss
from torchrl_oes.testing import FakeManiSkillEnv
from torchrl_oes.transforms import TrajectoryPerturbation

H, A, N = 4, 2, 8

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=[pytest.mark.cuda,
                                pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")]),
]


def _dev(device: str) -> torch.device:
    """``device`` as tensors report it: ``"cuda"`` is ``cuda:0`` (the current device) on a tensor,
    and ``torch.device("cuda") != torch.device("cuda:0")``."""
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", torch.cuda.current_device())
    return dev


def _stack(device: str, *, mirrored: bool = False, sigma: float = 0.2):
    sim = FakeManiSkillEnv(N, action_dim=A, max_episode_steps=12, radius=0.3, device=device)
    env = TransformedEnv(ManiSkillWrapper(sim, scenes="fixed" if mirrored else "random"), ChunkedAction(H))
    perturbation = TrajectoryPerturbation(sigma=sigma, seed=0, mirrored=mirrored)
    env.append_transform(perturbation)
    torch.manual_seed(0)
    actor = make_flow_actor(2 * A, A, H, hidden=32, depth=1, num_steps=2, mirror_noise=mirrored).to(device)
    return env, perturbation, actor


@pytest.mark.parametrize("device", DEVICES)
def test_an_online_es_update_on_the_batched_env_path(device):
    env, perturbation, actor = _stack(device)
    assert env.device == _dev(device)
    collector = Collector(env, actor, frames_per_batch=N * 3, total_frames=N * 3 * 20,
                          auto_register_policy_transforms=False)
    sampler = SuccessRatioSampler(num_trajectories=4, success_fraction=0.75, max_staleness=None)
    rb = ReplayBuffer(storage=LazyTensorStorage(4096, device=device), sampler=sampler, batch_size=4)
    loss_fn = OnlineESLoss(actor)
    optim = torch.optim.Adam(actor.action_expert.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in actor.action_expert.parameters()]
    updates = 0
    for batch in collector:
        assert batch["action"].device == _dev(device)
        assert batch["next", "action_executed"].device == _dev(device)
        rb.extend(batch.reshape(-1))
        if rb.can_sample():
            omega = rb.sample()
            assert omega.device == _dev(device)
            out = loss_fn(omega)
            assert out["loss_oes"].device == _dev(device)
            assert torch.isfinite(out["loss_oes"])
            assert float(out["drift"]) < 1e-4  # the stored z regenerates the chunk that ran
            assert float(out["num_success"]) >= 3 and float(out["num_failure"]) <= 1
            optim.zero_grad()
            out["loss_oes"].backward()
            assert all(torch.isfinite(p.grad).all() for p in actor.action_expert.parameters())
            optim.step()
            sampler.update_policy_version()
            perturbation.step_schedule()
            collector.update_policy_weights_()
            updates += 1
            if updates == 2:
                break
    collector.shutdown()
    assert updates == 2
    assert any(not torch.equal(b, p) for b, p in zip(before, actor.action_expert.parameters()))


@pytest.mark.parametrize("device", DEVICES)
def test_mirrored_pairs_share_z_and_flip_eps_on_the_batched_env_path(device):
    env, _, actor = _stack(device, mirrored=True, sigma=0.1)
    with torch.no_grad():
        data = env.rollout(2, actor, break_when_any_done=False)
    assert data["action"].device == _dev(device)
    z, eps = data["flow_noise"], data["next", "action_noise"]
    torch.testing.assert_close(z[0::2], z[1::2])  # rows 2i and 2i + 1: one latent sequence
    torch.testing.assert_close(eps[0::2], -eps[1::2])  # and +eps / -eps
    assert eps.abs().sum() > 0


@pytest.mark.parametrize("device", DEVICES)
def test_grpo_group_advantages_on_the_returns_device(device):
    """GRPO's returns come from the rollout's device (cuda on the GPU sim), its group ids from the CPU."""
    from torchrl_oes.rl import group_normalized_advantages

    returns = torch.tensor([1.0, 0.0, 3.0, 1.0], device=device)
    out = group_normalized_advantages(returns, torch.tensor([0, 0, 1, 1]))
    assert out.device == returns.device
    torch.testing.assert_close(out.cpu(), torch.tensor([1.0, -1.0, 1.0, -1.0]), atol=1e-4, rtol=0)


@pytest.mark.parametrize("device", DEVICES)
def test_an_evaluation_records_the_device_its_sim_ran_on(device):
    """A scene seed is another scene on ManiSkill's GPU sim: results say which sim made them."""
    from torchrl_oes.evaluation import evaluate_policy

    env, perturbation, actor = _stack(device)
    with perturbation.disabled():
        res = evaluate_policy(actor, env, num_episodes=4, seed=0, progress=False)
    assert res.num_episodes == 4 and res.sim_device == _dev(device).type
    env.close()


@pytest.mark.parametrize("device", DEVICES)
def test_the_sim_device_is_the_innermost_env_s(device):
    """A CPU sim whose outputs are cast to ``device`` (or batched onto it) still ran on the CPU."""
    from torchrl.envs import DeviceCastTransform, SerialEnv

    from torchrl_oes.evaluation import _sim_device_type

    sim = ManiSkillWrapper(FakeManiSkillEnv(2, action_dim=A), scenes="fixed")
    cast = TransformedEnv(TransformedEnv(sim, ChunkedAction(H)), DeviceCastTransform(device, "cpu"))
    assert cast.device.type == _dev(device).type and _sim_device_type(cast) == "cpu"
    workers = SerialEnv(2, lambda: ManiSkillWrapper(FakeManiSkillEnv(1, action_dim=A), scenes="fixed"),
                        device=device)
    assert _sim_device_type(TransformedEnv(workers, ChunkedAction(H))) == "cpu"
    workers.close(raise_if_closed=False)
