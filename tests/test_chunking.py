"""ChunkedAction (TorchRL MultiAction with a fixed chunk length) on simulator-free envs."""
from __future__ import annotations

import pytest
import torch
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_oes.envs import ChunkedAction
from torchrl_oes.testing import ToyChunkEnv


@pytest.mark.parametrize("categorical", [True, False])
def test_discrete_action_specs_keep_their_kind(categorical):
    """A Categorical / OneHot action spec is repeated H times, not rebuilt without its ``n``."""
    base = GymEnv("CartPole-v1", categorical_action_encoding=categorical)
    env = TransformedEnv(base, ChunkedAction(3))
    spec = env.action_spec
    per_step = base.action_spec
    assert type(spec) is type(per_step) and spec.space.n == per_step.space.n == 2
    assert spec.shape == (3, *per_step.shape)
    check_env_specs(env)
    env.close()


def test_an_unchunked_action_is_refused_even_when_action_dim_equals_h():
    env = TransformedEnv(ToyChunkEnv(batch_size=(2,), chunk_size=None, action_dim=4), ChunkedAction(4))
    assert env.action_spec.shape == (2, 4, 4)
    td = env.reset()
    td["action"] = torch.zeros(2, 4)  # one action per env, [B, action_dim] with action_dim == H
    with pytest.raises(ValueError, match=r"ChunkedAction expects 'action' of shape \[\*batch, 4, action_dim\]"):
        env.step(td)
    td["action"] = torch.zeros(2, 4, 3)  # a chunk of the wrong action size
    with pytest.raises(ValueError, match=r"\[\*batch, 4, 4\] here.*got \(2, 4, 3\)"):
        env.step(td)
    td["action"] = torch.zeros(2, 4, 4)
    out = env.step(td)
    assert out["next", "observation"].shape[0] == 2 and out["next", "reward"].shape == (2, 1)


def test_stack_rewards_is_honoured_and_a_conflict_refused():
    assert ChunkedAction(4).reward_aggregation == "sum"
    stacked = ChunkedAction(4, stack_rewards=True)
    assert stacked.stack_rewards and stacked.reward_aggregation is None
    env = TransformedEnv(ToyChunkEnv(batch_size=(2,), chunk_size=None), stacked)
    assert env.reward_spec.shape[:2] == (2, -1)  # one reward per executed step, as MultiAction
    assert not ChunkedAction(4, stack_rewards=False).stack_rewards
    assert ChunkedAction(4, reward_aggregation="stack", stack_rewards=True).stack_rewards
    with pytest.raises(ValueError, match="disagree"):
        ChunkedAction(4, reward_aggregation="sum", stack_rewards=True)


def test_a_cloned_chunked_action_reads_its_new_env_s_action_shape():
    first = TransformedEnv(ToyChunkEnv(batch_size=(2,), chunk_size=None, action_dim=2), ChunkedAction(4))
    assert first.action_spec.shape == (2, 4, 2)
    second = TransformedEnv(ToyChunkEnv(batch_size=(2,), chunk_size=None, action_dim=3), first.transform.clone())
    td = second.reset()  # no spec access before the step
    td["action"] = torch.zeros(2, 4, 3)
    second.step(td)
    td["action"] = torch.zeros(2, 4, 2)
    with pytest.raises(ValueError, match=r"\[\*batch, 4, 3\] here"):
        second.step(td)


def test_the_shape_check_follows_the_env_object_not_its_id(monkeypatch):
    """The remembered chunk shapes belong to one env object: a later env at a reused address (an
    ``id()`` a garbage-collected env had, forced here for every object) reads its own."""
    import pickle

    import torchrl_oes.envs.chunking as chunking

    monkeypatch.setattr(chunking, "id", lambda obj: 0, raising=False)  # every object "at one address"
    transform = ChunkedAction(4)
    first = TransformedEnv(ToyChunkEnv(batch_size=(2,), chunk_size=None, action_dim=2), transform)
    td = first.reset()
    td["action"] = torch.zeros(2, 4, 2)
    first.step(td)  # shapes read from the first env
    transform.reset_parent()  # moved, as it is, to an env with another action size
    second = TransformedEnv(ToyChunkEnv(batch_size=(2,), chunk_size=None, action_dim=3), transform)
    td = second.reset()
    td["action"] = torch.zeros(2, 4, 3)
    second.step(td)
    td["action"] = torch.zeros(2, 4, 2)
    with pytest.raises(ValueError, match=r"\[\*batch, 4, 3\] here"):
        second.step(td)
    # a pickled copy (what ParallelEnv workers get) reads its own env's shapes again
    copy = pickle.loads(pickle.dumps(second))
    td = copy.reset()
    td["action"] = torch.zeros(2, 4, 3)
    copy.step(td)


def test_a_chunked_action_outside_an_env_says_so():
    from tensordict import TensorDict
    from torchrl.envs import Compose

    for transform in (ChunkedAction(4), Compose(ChunkedAction(4))):
        with pytest.raises(RuntimeError, match="ChunkedAction executes chunks in an env"):
            transform.inv(TensorDict(action=torch.zeros(2, 4, 2), batch_size=[2]))
