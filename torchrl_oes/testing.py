"""Small self-contained pieces to test the Online-ES components without a simulator.

* :class:`ToyChunkEnv`: a TorchRL :class:`~torchrl.envs.EnvBase` whose action is a chunk
  ``[*B, H, A]`` and which reports ``"success"`` / ``"done"`` like the ManiSkill env does.
* :class:`FakeManiSkillEnv`: a batched stand-in for a ManiSkill3 GPU-sim env (the part of
  ManiSkill's ``BaseEnv`` API that :class:`~torchrl_oes.envs.ManiSkillWrapper` uses: ``num_envs``
  rows in one object, partial resets through ``options["env_idx"]``, ``get_state_dict`` /
  ``reset_to_env_states``), so the wrapper's batched path runs on machines without CUDA.
* :class:`ToyChunkPolicy`: a linear policy ``chunk = W [enc(obs), z] + b`` that follows the
  *regenerate contract* of ``docs/design.md`` (writes ``"action"`` and ``"flow_noise"``, and
  ``regenerate(td)`` recomputes the chunk from the stored ``z`` with gradients).

Both are deliberately tiny (CPU, a few parameters) so that tests run in milliseconds.
"""
from __future__ import annotations

import operator
from typing import Literal, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["FakeManiSkillEnv", "SimStepCounter", "ToyChunkEnv", "ToyChunkPolicy"]


class ToyChunkEnv(EnvBase):
    """A point-mass env stepped one action chunk at a time.

    State: a position ``p`` in ``R^A`` (the observation). One env step executes a whole chunk
    ``a`` of shape ``[H, A]`` (env units, clipped to ``[-1, 1]``). With ``chunk_size=None`` the
    env is a plain per-step env (action ``[*B, A]``, ``H = 1``), to be chunked by TorchRL's
    ``MultiAction`` / ``torchrl_oes.envs.ChunkedAction``.

    * ``task="reach"``: ``p <- p + dt * a_h`` for each of the ``H`` actions; success when
      ``||p - goal|| < radius`` after a chunk. The episode terminates on success and is truncated
      after ``max_chunks`` chunks.
    * ``task="match"``: a black-box objective on the executed chunk itself: success when
      ``||a - target_chunk|| < radius``. Use ``max_chunks=1`` for one-chunk episodes.

    Outputs ``"observation"`` ``[*B, A]``, ``"success"`` bool ``[*B, 1]``, ``"reward"``
    (``success`` as float) and ``"done"`` / ``"terminated"`` / ``"truncated"``; supports partial
    resets (``"_reset"``) so that it runs inside a TorchRL collector.

    Args:
        batch_size (sequence of int, optional): the env batch size. Defaults to ``()``.

    Keyword Args:
        chunk_size (int, optional): ``H``; ``None`` for a per-step env. Defaults to ``4``.
        action_dim (int): ``A``. Defaults to ``2``.
        task (str): ``"reach"`` or ``"match"``. Defaults to ``"reach"``.
        max_chunks (int): episode length limit, in chunks. Defaults to ``4``.
        radius (float): success radius. Defaults to ``0.25``.
        dt (float): integration step of the ``"reach"`` task. Defaults to ``0.1``.
        goal (torch.Tensor, optional): ``[A]`` goal of ``"reach"``. Defaults to ``0.3``.
        target_chunk (torch.Tensor, optional): ``[H, A]`` target of ``"match"``.
            Defaults to ``0.5``.
        init_noise (float): std of the initial position around the origin. Defaults to ``0.05``.
        device (torch.device, optional): the env device. Defaults to CPU.

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_oes.testing import ToyChunkEnv
        >>> env = ToyChunkEnv(batch_size=[3], chunk_size=4, action_dim=2)
        >>> check_env_specs(env)
        >>> env.action_spec.shape
        torch.Size([3, 4, 2])
    """

    def __init__(
        self,
        batch_size: Sequence[int] = (),
        *,
        chunk_size: int | None = 4,
        action_dim: int = 2,
        task: Literal["reach", "match"] = "reach",
        max_chunks: int = 4,
        radius: float = 0.25,
        dt: float = 0.1,
        goal: torch.Tensor | None = None,
        target_chunk: torch.Tensor | None = None,
        init_noise: float = 0.05,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__(batch_size=torch.Size(batch_size), device=device)
        if task not in ("reach", "match"):
            raise ValueError(f"task must be 'reach' or 'match', got {task!r}.")
        self.per_step = chunk_size is None
        if self.per_step and task != "reach":
            raise ValueError("chunk_size=None (per-step env) supports task='reach' only.")
        chunk_size = 1 if chunk_size is None else chunk_size
        self.chunk_size = int(chunk_size)
        self.action_dim = int(action_dim)
        self.task = task
        self.max_chunks = int(max_chunks)
        self.radius = float(radius)
        self.dt = float(dt)
        self.init_noise = float(init_noise)
        goal = torch.full((action_dim,), 0.3) if goal is None else torch.as_tensor(goal)
        target = (
            torch.full((chunk_size, action_dim), 0.5)
            if target_chunk is None
            else torch.as_tensor(target_chunk)
        )
        self.register_buffer("goal", goal.float().to(self.device))
        self.register_buffer("target_chunk", target.float().to(self.device))
        self._generator = torch.Generator(device=self.device)
        self._generator.manual_seed(0)
        B = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*B, action_dim), device=self.device),
            success=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device),
            step_count=Unbounded(shape=(*B, 1), dtype=torch.int64, device=self.device),
            shape=B,
            device=self.device,
        )
        action_shape = (action_dim,) if self.per_step else (chunk_size, action_dim)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*B, *action_shape), device=self.device)
        self.reward_spec = Unbounded(shape=(*B, 1), device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device),
            shape=B,
            device=self.device,
        )
        self._pos = torch.zeros(*B, action_dim, device=self.device)
        self._count = torch.zeros(*B, 1, dtype=torch.int64, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.batch_size
        reset = None if tensordict is None else tensordict.get("_reset", None)
        new_pos = self.init_noise * torch.randn(
            *B, self.action_dim, generator=self._generator, device=self.device
        )
        if reset is None:
            self._pos = new_pos
            self._count = torch.zeros_like(self._count)
        else:
            reset = reset.reshape(*B, 1)
            self._pos = torch.where(reset, new_pos, self._pos)
            self._count = torch.where(reset, torch.zeros_like(self._count), self._count)
        false = torch.zeros(*B, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "observation": self._pos.clone(),
                "success": false.clone(),
                "step_count": self._count.clone(),
                "done": false.clone(),
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=B,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").clamp(-1.0, 1.0)
        if self.per_step:
            action = action.unsqueeze(-2)
        if action.shape[-2:] != (self.chunk_size, self.action_dim):
            raise ValueError(
                f"ToyChunkEnv expects a chunk [*B, {self.chunk_size}, {self.action_dim}], "
                f"got {tuple(action.shape)}."
            )
        if self.task == "reach":
            self._pos = self._pos + self.dt * action.sum(-2)
            dist = (self._pos - self.goal).norm(dim=-1, keepdim=True)
        else:
            dist = (action - self.target_chunk).flatten(-2).norm(dim=-1, keepdim=True)
        success = dist < self.radius
        self._count = self._count + 1
        truncated = (self._count >= self.max_chunks) & ~success
        done = success | truncated
        return TensorDict(
            {
                "observation": self._pos.clone(),
                "success": success,
                "reward": success.float(),
                "step_count": self._count.clone(),
                "done": done,
                "terminated": success.clone(),
                "truncated": truncated,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._generator.manual_seed(int(seed))


class FakeManiSkillEnv:
    """A CPU stand-in for ``gym.make(task, num_envs=N, sim_backend="physx_cuda")``.

    ManiSkill's GPU sim holds all ``N`` envs in one object and returns batched torch tensors;
    the CPU sim allows ``num_envs=1`` only. This class mimics the batched API closely enough for
    :class:`~torchrl_oes.envs.ManiSkillWrapper` (and everything above it: chunking, the
    perturbation transform, a TorchRL collector, the Online-ES sampler) to run its GPU code path
    without a GPU: the physics is a point mass (``pos += speed * clip(action)`` per step) that
    must reach a goal (``success`` when ``||pos - goal|| < radius``; ManiSkill's ``terminated`` on
    success, ``truncated`` at ``max_episode_steps``).

    As on ManiSkill's GPU sim: ``reset(seed=s, options={"env_idx": idx})`` resets only the rows
    ``idx`` (all rows without it) and draws their placements from one generator seeded by ``s``
    (the batch's scenes come from the one seed; without a seed: from torch's global generator);
    ``options["reset_to_env_states"] = {"env_states": state}`` restores the rows ``idx`` to
    ``state`` (a :meth:`get_state_dict` slice); ``reset`` and ``step`` return observations and
    infos of all rows. There is no auto-reset.

    Args:
        num_envs (int): ``N``. Defaults to ``8``.

    Keyword Args:
        action_dim (int): ``A``; the observation is ``[pos, goal]`` (``2 A``). Defaults to ``2``.
        max_episode_steps (int): the time limit. Defaults to ``20``.
        radius (float): success radius. Defaults to ``0.15``.
        speed (float): distance per unit action and step. Defaults to ``0.1``.
        device: the "simulator" device. Defaults to CPU.

    Examples:
        >>> from torchrl_oes.envs import ManiSkillWrapper
        >>> from torchrl_oes.testing import FakeManiSkillEnv
        >>> env = ManiSkillWrapper(FakeManiSkillEnv(4), scenes="fixed")
        >>> env.batch_size, env.rollout(3)["next", "success"].shape
        (torch.Size([4]), torch.Size([4, 3, 1]))
    """

    spec = None

    def __init__(self, num_envs: int = 8, *, action_dim: int = 2, max_episode_steps: int = 20,
                 radius: float = 0.15, speed: float = 0.1, device="cpu") -> None:
        import gymnasium as gym
        import numpy as np

        self.num_envs, self.device = int(num_envs), torch.device(device)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (2 * action_dim,), np.float32)
        self.max_episode_steps, self.radius, self.speed = int(max_episode_steps), float(radius), float(speed)
        shape = (self.num_envs, int(action_dim))
        self.pos = torch.zeros(shape, device=self.device)
        self.goal = torch.zeros(shape, device=self.device)
        self.elapsed_steps = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        self.reset_calls: list[dict] = []  # (rows, seed, restored) of every reset, for tests
        self._generator = torch.Generator().manual_seed(0)

    @property
    def unwrapped(self) -> "FakeManiSkillEnv":
        return self

    def _obs(self) -> torch.Tensor:
        return torch.cat([self.pos, self.goal], -1)

    def get_info(self) -> dict:
        success = (self.pos - self.goal).norm(dim=-1) < self.radius
        return {"success": success, "fail": torch.zeros_like(success),
                "elapsed_steps": self.elapsed_steps.clone()}

    def get_state_dict(self) -> dict:
        return {"actors": {"cube": self.pos.clone(), "goal": self.goal.clone()}}

    def reset(self, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        idx = options.get("env_idx")
        idx = (torch.arange(self.num_envs, device=self.device) if idx is None
               else torch.as_tensor(idx, device=self.device).long().reshape(-1))
        generator = None  # unseeded: torch's global generator, as ManiSkill's tasks draw then
        if seed is not None:
            generator = self._generator.manual_seed(int(seed))
        states = options.get("reset_to_env_states")
        if states is not None:
            actors = states["env_states"]["actors"]
            if actors["cube"].shape[0] != idx.numel():
                raise ValueError(f"reset_to_env_states has {actors['cube'].shape[0]} rows for "
                                 f"{idx.numel()} envs in env_idx")
            self.pos[idx], self.goal[idx] = actors["cube"].to(self.device), actors["goal"].to(self.device)
        else:
            a = self.pos.shape[-1]
            for row in idx.tolist():  # row by row: the first row's scene does not depend on N
                self.pos[row] = (0.05 * torch.randn(a, generator=generator)).to(self.device)
                self.goal[row] = (0.2 + 0.2 * torch.rand(a, generator=generator)).to(self.device)
        self.elapsed_steps[idx] = 0
        self.reset_calls.append({"rows": idx.tolist(), "seed": seed, "restored": states is not None})
        return self._obs(), self.get_info()

    def step(self, action):
        action = torch.as_tensor(action, device=self.device, dtype=torch.float32)
        if tuple(action.shape) != tuple(self.pos.shape):
            raise ValueError(f"action of shape {tuple(action.shape)}, expected {tuple(self.pos.shape)}")
        self.pos = self.pos + self.speed * action.clamp(-1.0, 1.0)
        self.elapsed_steps = self.elapsed_steps + 1
        info = self.get_info()
        truncated = self.elapsed_steps >= self.max_episode_steps
        return self._obs(), info["success"].float(), info["success"].clone(), truncated, info

    def close(self) -> None:
        pass


class ToyChunkPolicy(TensorDictModuleBase):
    """A linear chunk policy following the regenerate contract of ``docs/design.md``.

    ``chunk = reshape(W [encoder(obs), flatten(z)] + b, [H, A])`` with ``z ~ N(0, I)`` of the
    chunk's shape. The ``encoder`` (a linear map) is frozen; ``action_expert`` (the linear map
    ``W, b``) is the only trainable part. :meth:`forward` writes ``"action"`` (the chunk ``τ``) and
    ``"flow_noise"`` (``z``); :meth:`regenerate` recomputes the chunk from the stored ``z`` with
    gradients -- bit-identical to what forward wrote.

    Args:
        obs_dim (int): observation size.
        chunk_size (int): ``H``.
        action_dim (int): ``A``.

    Keyword Args:
        in_keys (sequence of NestedKey, optional): observation entries (concatenated).
            Defaults to ``["observation"]``.
        noise_key (NestedKey, optional): where ``z`` is written. Defaults to ``"flow_noise"``.
        action_key (NestedKey, optional): where the chunk is written. Defaults to ``"action"``.
        noise_scale (float): multiplies the initial ``z`` weights. Defaults to ``0.1``.
        generator (torch.Generator, optional): for ``z``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_oes.testing import ToyChunkPolicy
        >>> policy = ToyChunkPolicy(2, 4, 2)
        >>> td = policy(TensorDict({"observation": torch.zeros(3, 2)}, batch_size=[3]))
        >>> td["action"].shape, td["flow_noise"].shape
        (torch.Size([3, 4, 2]), torch.Size([3, 4, 2]))
        >>> torch.equal(policy.regenerate(td), td["action"])
        True
    """

    def __init__(
        self,
        obs_dim: int,
        chunk_size: int,
        action_dim: int,
        *,
        in_keys: Sequence[NestedKey] | None = None,
        noise_key: NestedKey = "flow_noise",
        action_key: NestedKey = "action",
        noise_scale: float = 0.1,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.in_keys = list(in_keys) if in_keys is not None else ["observation"]
        self.noise_key = noise_key
        self.action_key = action_key
        self.out_keys = [action_key, noise_key]
        try:
            valid = not isinstance(chunk_size, bool) and operator.index(chunk_size) >= 1
        except TypeError:
            valid = False
        if not valid:
            raise ValueError(f"ToyChunkPolicy: chunk_size must be an int >= 1 (it emits chunks), got {chunk_size!r}.")
        self.chunk_size = int(chunk_size)
        self.action_dim = int(action_dim)
        self.generator = generator
        self.encoder = nn.Linear(obs_dim, obs_dim)
        self.encoder.requires_grad_(False)
        flat = self.chunk_size * self.action_dim
        self.action_expert = nn.Linear(obs_dim + flat, flat)
        with torch.no_grad():
            self.action_expert.weight[:, obs_dim:].mul_(noise_scale)

    def _features(self, tensordict: TensorDictBase) -> torch.Tensor:
        obs = [tensordict.get(key) for key in self.in_keys]
        return self.encoder(torch.cat(obs, -1) if len(obs) > 1 else obs[0])

    def regenerate(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Recomputes the chunk from the observation and the stored ``z``, with gradients."""
        features = self._features(tensordict)
        z = tensordict.get(self.noise_key)
        x = torch.cat([features, z.flatten(-2)], -1)
        return self.action_expert(x).unflatten(-1, (self.chunk_size, self.action_dim))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.in_keys[0])
        z = torch.randn(
            *tensordict.batch_size,
            self.chunk_size,
            self.action_dim,
            generator=self.generator,
            device=obs.device,
            dtype=obs.dtype,
        )
        tensordict.set(self.noise_key, z)
        tensordict.set(self.action_key, self.regenerate(tensordict))
        return tensordict


class SimStepCounter:
    """Counts the simulator steps that run under a (transformed) :class:`~torchrl_oes.envs.ManiSkillWrapper`.

    For throughput measurements: a chunk of ``H`` actions runs fewer than ``H`` steps when its
    episode ends inside it (:class:`~torchrl_oes.envs.ChunkedAction` skips the rest), so ``chunks
    * H`` over-counts. This wraps the ManiSkill env's ``step``; each call adds the env's number of
    rows (a batched GPU-sim env steps all its rows at once, as a raw ``gym`` loop does). In-process
    envs only (not the workers of a :class:`~torchrl.envs.ParallelEnv`).

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_oes.envs import ChunkedAction, ManiSkillWrapper
        >>> env = TransformedEnv(ManiSkillWrapper(FakeManiSkillEnv(2, max_episode_steps=3), scenes="fixed"),
        ...                      ChunkedAction(4))
        >>> counter = SimStepCounter(env)
        >>> _ = env.rollout(1)  # one chunk of 4 actions; the episodes end after 3
        >>> counter.steps
        6
    """

    def __init__(self, env) -> None:
        from torchrl.envs import TransformedEnv

        from torchrl_oes.envs import ManiSkillWrapper

        base = env.base_env if isinstance(env, TransformedEnv) else env
        if not isinstance(base, ManiSkillWrapper):
            raise TypeError(f"SimStepCounter needs a ManiSkillWrapper (or a TransformedEnv of one), got {type(env).__name__}.")
        sim = base._env
        self.steps = 0
        rows, step = int(base._num_rows), sim.step

        def counted(*args, **kwargs):
            self.steps += rows
            return step(*args, **kwargs)

        sim.step = counted
