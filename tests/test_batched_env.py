"""The wrapper's batched (GPU-sim) code path, on a CPU stand-in for ManiSkill's GPU sim.

ManiSkill's CPU sim runs one env per process, so the batched path of ManiSkillWrapper -- one sim
object holding N envs, per-row scene restores through ``reset_to_env_states``, partial resets,
the ``_step`` mask of a chunk that ends early -- only runs on a CUDA machine with the real sim.
:class:`torchrl_oes.testing.FakeManiSkillEnv` has the same API (a point-mass task), so these
tests run that path here; the CUDA tests in test_envs.py / test_oes_recipe.py check the real sim.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import ActionScaling, Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_oes.data import SuccessRatioSampler
from torchrl_oes.envs import ChunkedAction, ManiSkillWrapper
from torchrl_oes.objectives import OnlineESLoss
from torchrl_oes.testing import FakeManiSkillEnv, ToyChunkPolicy
from torchrl_oes.transforms import TrajectoryPerturbation


def _scene_obs(seed: int) -> torch.Tensor:
    """The initial observation of the scene with this seed (the first row a seeded reset draws)."""
    return FakeManiSkillEnv(1).reset(seed=seed)[0][0]


def test_rows_start_from_their_scene_and_partial_resets_restore_only_their_rows():
    sim = FakeManiSkillEnv(6)
    env = ManiSkillWrapper(sim, scenes={"mode": "pool", "num_scenes": 3, "order": "cycle"})
    assert env.batch_size == (6,) and env._scene_reset == "state"  # batched: restore states
    check_env_specs(env)
    td = env.reset()
    seeds = td["scene_seed"].squeeze(-1)
    assert len(set(seeds.tolist())) == 3  # the pool is spread over the rows
    for row, seed in enumerate(seeds.tolist()):
        torch.testing.assert_close(td["observation"][row], _scene_obs(seed))
    for _ in range(3):
        td["action"] = env.action_spec.rand()
        td = env.step(td)["next"]
    before = td["observation"].clone()
    mask = torch.zeros(6, 1, dtype=torch.bool)
    mask[[1, 4]] = True
    td["_reset"] = mask
    out = env.reset(td)
    assert sim.reset_calls[-1] == {"rows": [1, 4], "seed": None, "restored": True}
    for row in (1, 4):
        torch.testing.assert_close(out["observation"][row], _scene_obs(int(out["scene_seed"][row])))
    keep = [0, 2, 3, 5]
    torch.testing.assert_close(out["observation"][keep], before[keep])


def test_a_random_scene_partial_reset_seeds_torch_not_maniskill():
    """ManiSkill's reset(seed=...) builds 2 x num_envs numpy RandomStates (≈ 0.37 s at 1024 envs);
    a partial reset of a batched env in "random" mode seeds torch's generators instead (forked:
    the caller's stream is left as it was), so the draw stays reproducible from the scene seed."""
    sim = FakeManiSkillEnv(4)
    env = ManiSkillWrapper(sim, scenes="random")
    env.set_seed(7)
    td = env.reset()
    assert sim.reset_calls[-1]["seed"] is not None  # a full reset seeds ManiSkill as before
    td["action"] = env.action_spec.rand()
    td = env.step(td)["next"]
    mask = torch.zeros(4, 1, dtype=torch.bool)
    mask[[1, 3]] = True
    td["_reset"] = mask
    torch.manual_seed(123)
    caller = torch.get_rng_state()
    out = env.reset(td)
    assert sim.reset_calls[-1] == {"rows": [1, 3], "seed": None, "restored": False}
    assert torch.equal(torch.get_rng_state(), caller)
    seed = int(out["scene_seed"][1])
    torch.manual_seed(seed)  # what ManiSkill's tasks draw from under manual_seed(seed)
    for row in (1, 3):
        pos, goal = 0.05 * torch.randn(2), 0.2 + 0.2 * torch.rand(2)
        torch.testing.assert_close(out["observation"][row], torch.cat([pos, goal]))
    # the episode RandomState (ManiSkill's scene builders draw the robot's joint noise from it) is
    # seeded as reset(seed=s) seeds it; with enhanced_determinism (every row's own RandomState) the
    # reset is ManiSkill's seeded one
    import numpy as np

    sim._episode_rng = np.random.RandomState(0)
    out = env.reset(out.set("_reset", mask))
    assert sim.reset_calls[-1]["seed"] is None
    expected = np.random.RandomState(int(out["scene_seed"][1])).normal(size=3)
    np.testing.assert_allclose(sim._episode_rng.normal(size=3), expected)
    sim._enhanced_determinism = True
    out = env.reset(out.set("_reset", mask))
    assert sim.reset_calls[-1] == {"rows": [1, 3], "seed": int(out["scene_seed"][1]), "restored": False}


def test_a_chunk_stops_the_rows_whose_episode_ends_mid_chunk():
    sim = FakeManiSkillEnv(2, max_episode_steps=50, speed=0.1, radius=0.1)
    env = TransformedEnv(ManiSkillWrapper(sim, scenes="fixed"), ChunkedAction(8))
    td = env.reset()
    start = sim.pos.clone()
    to_goal = (sim.goal[0] - sim.pos[0]) / (sim.goal[0] - sim.pos[0]).abs().max()
    chunk = torch.zeros(2, 8, 2)
    chunk[0] = to_goal  # row 0 heads straight for the goal: it arrives within the chunk
    td["action"] = chunk
    out = env.step(td)["next"]
    assert bool(out["success"][0]) and bool(out["done"][0]) and not bool(out["done"][1])
    # row 0 stopped at its first success: replay the chunk one step at a time to find it
    pos, steps = start[0].clone(), 0
    while (pos - sim.goal[0]).norm() >= sim.radius:
        pos, steps = pos + sim.speed * to_goal.clamp(-1, 1), steps + 1
    assert steps < 8, "the chunk must end the episode before its last action for this test"
    torch.testing.assert_close(sim.pos[0], pos)
    torch.testing.assert_close(sim.pos[1], start[1])  # zero actions: row 1 did not move


def test_online_es_fills_omega_from_one_batched_env_in_one_go():
    torch.manual_seed(0)
    sim = FakeManiSkillEnv(32, max_episode_steps=12, radius=0.15)
    perturbation = TrajectoryPerturbation(sigma=0.3, seed=0)
    env = TransformedEnv(ManiSkillWrapper(sim, scenes="fixed"),
                         Compose(ChunkedAction(4), ActionScaling(loc=0.0, scale=1.0), perturbation))
    check_env_specs(env)
    policy = ToyChunkPolicy(4, 4, 2, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        policy.action_expert.weight.zero_()
        policy.action_expert.bias.fill_(0.2)  # toward the goal: some rows arrive, some do not
    # one batch = one whole episode (3 chunks) of each of the 32 rows
    collector = Collector(env, policy, frames_per_batch=32 * 3, total_frames=-1,
                          auto_register_policy_transforms=False)
    sampler = SuccessRatioSampler(num_trajectories=10, success_fraction=0.8)
    rb = ReplayBuffer(storage=LazyTensorStorage(2000), sampler=sampler, batch_size=10)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == (32, 3)
    traj = batch["collector", "traj_ids"]
    assert len(set(traj[:, 0].tolist())) == 32  # one trajectory per row
    done = batch["next", "done"].squeeze(-1)
    successes = int(batch["next", "success"].squeeze(-1)[done].sum())
    assert 8 <= successes and int(done.sum()) - successes >= 2, "needs both outcomes to fill Omega"
    rb.extend(batch.reshape(-1))
    assert rb.can_sample()  # Omega filled from the first batch of the parallel rows
    omega = rb.sample()
    out = OnlineESLoss(policy)(omega)
    out["loss_oes"].backward()
    assert (int(out["num_success"]), int(out["num_failure"])) == (8, 2)
    assert float(out["drift"]) < 1e-5  # the regenerated chunks are the ones executed
    assert policy.action_expert.weight.grad.abs().sum() > 0
    # the perturbed chunk minus the policy's chunk is the recorded noise, row by row
    torch.testing.assert_close(batch["next", "action_perturbed"] - batch["action"],
                               batch["next", "action_noise"])


def test_random_scenes_on_a_batched_env_are_labelled_with_the_seed_that_placed_them():
    # ManiSkill's GPU sim places every row of one reset call from the call's first seed; the rows
    # carry that seed, and a single-row env reset with it reproduces the first row's scene
    env = ManiSkillWrapper(FakeManiSkillEnv(4), scenes="random")
    env.set_seed(3)
    for _ in range(2):
        td = env.reset()
        seeds = td["scene_seed"].view(-1)
        assert (seeds == seeds[0]).all() and (td["scene_id"] == -1).all()
        torch.testing.assert_close(td["observation"][0], _scene_obs(int(seeds[0])))
        assert not torch.equal(td["observation"][0], td["observation"][1])  # distinct placements


def test_seeded_scene_reset_is_refused_for_labelled_scenes_on_a_batched_env():
    import pytest

    for scenes in (3, {"mode": "pool", "num_scenes": 3}):
        with pytest.raises(ValueError, match="scene_reset='seed' with num_envs=4"):
            ManiSkillWrapper(FakeManiSkillEnv(4), scenes=scenes, scene_reset="seed")
    env = ManiSkillWrapper(FakeManiSkillEnv(4), scenes="random", scene_reset="seed")  # one seed per call: fine
    assert env._scene_reset == "seed" and env.reset()["scene_id"].eq(-1).all()
    env = ManiSkillWrapper(FakeManiSkillEnv(1), scenes=3, scene_reset="seed")  # exact on a single env
    assert env._scene_reset == "seed" and env.reset()["scene_id"].item() in (0, 1, 2)


def test_state_restore_warns_once_for_a_task_it_was_not_checked_on():
    import types
    import warnings

    import pytest

    from torchrl_oes.envs import maniskill

    class Unchecked(FakeManiSkillEnv):
        spec = types.SimpleNamespace(id="RollBall-v1")

    class Checked(FakeManiSkillEnv):
        spec = types.SimpleNamespace(id="PushCube-v1")

    maniskill._WARNED_STATE_RESTORE.discard("RollBall-v1")
    with pytest.warns(UserWarning, match="RollBall-v1.*_initialize_episode"):
        ManiSkillWrapper(Unchecked(4), scenes=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ManiSkillWrapper(Unchecked(4), scenes=3)  # once per task
        ManiSkillWrapper(Checked(4), scenes=3)
        ManiSkillWrapper(Unchecked(4), scenes="random")  # nothing is restored


def test_a_scene_solved_at_reset_counts_for_success_once():
    # radius 0.6: every scene starts inside the goal; one full step away leaves it
    env = ManiSkillWrapper(FakeManiSkillEnv(2, radius=0.6, speed=1.0), scenes=3, ignore_terminations=True)
    td = env.reset()
    assert td["success_once"].all()
    td["action"] = -torch.ones(2, 2)
    out = env.step(td)["next"]
    assert not out["success"].any() and not out["success_at_end"].any()
    assert out["success_once"].all()


def test_unseeded_workers_draw_different_random_scenes():
    import functools

    from torchrl.envs import SerialEnv

    def worker(i, n):
        return ManiSkillWrapper(FakeManiSkillEnv(1), batch_size=[], worker_index=i, num_workers=n)

    env = SerialEnv(3, [functools.partial(worker, i, 3) for i in range(3)])
    seeds = env.reset()["scene_seed"].view(-1)
    assert seeds.unique().numel() == 3, seeds
    env.close()


def test_a_task_without_success_runs_without_it_and_refuses_ignore_terminations():
    import pytest

    class NoSuccess(FakeManiSkillEnv):
        def get_info(self):
            info = super().get_info()
            del info["success"]
            return info

        def step(self, action):  # the stand-in's step reads its own success for the reward
            self.get_info = super().get_info
            try:
                out = super().step(action)
            finally:
                del self.get_info
            del out[-1]["success"]
            return out

    env = ManiSkillWrapper(NoSuccess(2, max_episode_steps=3), scenes=3)
    check_env_specs(env)
    rollout = env.rollout(5, break_when_any_done=False)  # partial resets included
    assert "success" not in rollout["next"].keys() and rollout["next", "done"].any()
    with pytest.raises(ValueError, match="no 'success' entry.*'elapsed_steps', 'fail'.*ignore_terminations=False"):
        ManiSkillWrapper(NoSuccess(2), scenes=3, ignore_terminations=True)


def test_rows_outside_the_step_mask_keep_their_last_output_across_resets():
    """A row outside ``"_step"`` reports its previous output: after a reset, the reset's (no reward,
    not done); after a partial reset, a row that was not reset keeps its last step's. (The sim
    steps every row; here the masked row's zero-action step reaches the time limit, which a
    fresh output would report as truncated.)"""
    env = ManiSkillWrapper(FakeManiSkillEnv(2, max_episode_steps=1), scenes="fixed")
    first = env.reset()
    out = env.step(TensorDict({"action": torch.ones(2, 2), "_step": torch.tensor([True, False])},
                              batch_size=[2]))["next"]
    torch.testing.assert_close(out["observation"][1], first["observation"][1])
    assert float(out["reward"][1]) == 0.0 and not bool(out["done"][1]) and not bool(out["truncated"][1])
    assert bool(out["truncated"][0])  # the active row's own step did reach the limit
    # two full steps, a partial reset of row 0, then a step of row 0 only: row 1 keeps its last output
    env = ManiSkillWrapper(FakeManiSkillEnv(2, max_episode_steps=3), scenes="fixed")
    env.reset()
    env.step(TensorDict({"action": torch.ones(2, 2)}, batch_size=[2]))
    last_row1 = env.step(TensorDict({"action": torch.ones(2, 2)}, batch_size=[2]))["next"][1].clone()
    assert not bool(last_row1["truncated"])
    env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, batch_size=[2]))
    masked = env.step(TensorDict({"action": torch.ones(2, 2), "_step": torch.tensor([True, False])},
                                 batch_size=[2]))["next"]
    assert (masked[1] == last_row1).all()


def test_sim_step_counter_counts_the_steps_that_ran_not_chunks_times_h():
    from torchrl_oes.testing import SimStepCounter

    # episodes of 5 steps, chunks of 4: each episode takes a full chunk and a chunk cut after 1 step
    env = TransformedEnv(ManiSkillWrapper(FakeManiSkillEnv(1, max_episode_steps=5, speed=0.0), scenes="fixed"),
                         ChunkedAction(4))
    counter = SimStepCounter(env)
    env.rollout(6, break_when_any_done=False)  # 6 chunks = 3 episodes
    assert counter.steps == 3 * 5 != 6 * 4
    batched = TransformedEnv(ManiSkillWrapper(FakeManiSkillEnv(3, max_episode_steps=5, speed=0.0), scenes="fixed"),
                             ChunkedAction(4))
    rows = SimStepCounter(batched)
    batched.rollout(2, break_when_any_done=False)
    assert rows.steps == 3 * 5  # one sim step moves every row
    plain = ManiSkillWrapper(FakeManiSkillEnv(2, max_episode_steps=5), scenes="fixed")  # no transform
    direct = SimStepCounter(plain)
    plain.rollout(3, break_when_any_done=False)
    assert direct.steps == 2 * 3
    with pytest.raises(TypeError, match="SimStepCounter needs a ManiSkillWrapper"):
        SimStepCounter(object())


def test_the_env_moves_only_to_its_simulators_device():
    env = ManiSkillWrapper(FakeManiSkillEnv(2), scenes="fixed")
    assert env.to("cpu") is env and env.to(torch.device("cpu", 0)) is env and env.device == torch.device("cpu")
    with pytest.raises(ValueError, match=r"\.to\('meta'\): the simulator's data is on cpu"):
        env.to("meta")
    assert env.rollout(2)["next", "observation"].device == torch.device("cpu")  # still usable


def test_judge_window_cohort_on_one_batched_env():
    # the GPU case: N rows step together, so at a weight change up to N episodes are in flight,
    # and Omega may fill within a horizon. With a change after every judgement, each judged window
    # is one cohort: the episodes begun after the change, up to the close, all finished
    from torchrl_oes.online_es import JudgeWindow

    sim = FakeManiSkillEnv(16, max_episode_steps=10, radius=0.25)
    env = TransformedEnv(ManiSkillWrapper(sim, scenes="random"), ChunkedAction(2))
    policy = ToyChunkPolicy(4, 2, 2, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        policy.action_expert.weight.zero_()
        policy.action_expert.bias.fill_(0.15)
    collector = Collector(env, policy, frames_per_batch=16 * 2, total_frames=16 * 2 * 30,
                          auto_register_policy_transforms=False)
    window = JudgeWindow("cohort")
    start_batch, end_batch, success = {}, {}, {}  # trajectory -> the batches it began / ended in
    judged, change, close = [], 0, None
    for k, batch in enumerate(collector):
        flat = batch.reshape(-1)
        window.observe(flat)
        for tid, done, ok in zip(flat["collector", "traj_ids"].tolist(), flat["next", "done"].reshape(-1).tolist(),
                                 flat["next", "success"].reshape(-1).tolist()):
            start_batch.setdefault(tid, k)
            if done:
                end_batch[tid], success[tid] = k, bool(ok)
        if window.pending[0] > 0:
            close = k if close is None else close
            if window.judgeable():
                # the cohort: begun in batches change..close (the weights of batches >= change)
                cohort = [t for t, b in start_batch.items() if change <= b <= close]
                assert all(t in end_batch for t in cohort)  # all of it finished
                judged.append(window.take())
                assert judged[-1] == (len(cohort), sum(success[t] for t in cohort))
                window.policy_changed()
                change, close = k + 1, None
    collector.shutdown()
    assert len(judged) >= 3 and window.num_left_out > 0
    assert 0 < sum(s for _, s in judged) < sum(n for n, _ in judged)  # successes and failures both judged


def test_the_replay_storage_holds_omega_and_the_running_episodes_not_n_times_omega():
    """The Online-ES storage used to scale as num_envs x |Ω| (≈ 29 GB of GPU memory at 1024 envs,
    |Ω| = 400); it holds 8 (|Ω| + 4) finished episodes and two running ones per env."""
    import warnings

    from torchrl_oes.online_es import replay_storage_size

    # the CPU default (2 envs, 13 chunks an episode, |Ω| = 400): the size its runs were measured with
    assert replay_storage_size(2, 13, 400) >= 2 * 13 * 404 * 4
    assert replay_storage_size(1024, 13, 400) < 100_000  # rows, ≈ 0.1 GB; was 21.5 M
    for bad in ((2.5, 13, 400), (2, 0, 400), (2, 13, True)):
        with pytest.raises(ValueError, match="replay_storage_size: .* must be an int >= 1"):
            replay_storage_size(*bad)
    # a batched env of 64 rows fills Ω (|Ω| = 10) from a storage of that size without overwriting
    # a chunk no scan has seen
    H, N = 4, 64
    sim = FakeManiSkillEnv(N, max_episode_steps=20, radius=0.5)
    env = TransformedEnv(ManiSkillWrapper(sim, scenes="random"), ChunkedAction(H))
    policy = ToyChunkPolicy(4, H, 2, generator=torch.Generator().manual_seed(0))
    sampler = SuccessRatioSampler(num_trajectories=10, success_fraction=0.8, max_staleness=None)
    size = replay_storage_size(N, 20 // H, 10)
    rb = ReplayBuffer(storage=LazyTensorStorage(size), sampler=sampler, batch_size=10)
    collector = Collector(env, policy, frames_per_batch=2 * N, total_frames=2 * N * 30)
    fills = 0
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="SuccessRatioSampler: the storage overwrote")
        for batch in collector:
            rb.extend(batch.reshape(-1))
            while rb.can_sample():
                assert len(rb.sample()["collector", "traj_ids"].unique()) == 10
                fills += 1
    collector.shutdown()
    assert len(rb) == size and fills >= 20  # it wrapped, and Ω kept filling
