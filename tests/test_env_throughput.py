"""benchmarks/env_throughput.py: the per-step time breakdown of (b) on the fake batched env."""
import pytest
import torch
from torchrl.envs import TransformedEnv

from torchrl_oes.envs import ChunkedAction, ManiSkillWrapper
from torchrl_oes.testing import FakeManiSkillEnv, SimStepCounter

from _scripts import load_script


@pytest.fixture(scope="module")
def bench():
    return load_script("benchmarks/env_throughput.py")


@pytest.mark.parametrize("chunk_size", [None, 4])
def test_breakdown_splits_the_time_and_restores_the_env(bench, chunk_size):
    base = ManiSkillWrapper(FakeManiSkillEnv(2, max_episode_steps=5), scenes="fixed")
    env = TransformedEnv(base, ChunkedAction(chunk_size)) if chunk_size else base
    counter = SimStepCounter(env)
    actions = torch.rand(64, 2, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    policy = bench.TablePolicy(actions, chunk_size)
    counting_step = base._env.__dict__["step"]  # SimStepCounter's
    parts = bench.breakdown(env, counter, policy, 40)
    assert set(parts) == {"sim", "wrapper", "torchrl", "total"}
    assert parts["sim"] > 0 and parts["wrapper"] > 0 and parts["torchrl"] > 0
    # the timers are gone and SimStepCounter still counts what runs
    assert "_step" not in base.__dict__ and "_reset" not in base.__dict__ and "reset" not in base._env.__dict__
    assert base._env.__dict__["step"] is counting_step
    before = counter.steps
    env.rollout(3, policy, break_when_any_done=False)
    assert counter.steps > before
    parts_again = bench.breakdown(env, counter, policy, 40)  # a second call times the same way
    assert parts_again["sim"] > 0


def test_too_few_steps_for_the_chunk_size_is_refused_by_name():
    import subprocess
    import sys

    from _scripts import ROOT

    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "env_throughput.py"), "--steps", "24",
                          "--chunk-size", "8"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--steps (24) must be >= 4 x --chunk-size (8)" in out.stderr
