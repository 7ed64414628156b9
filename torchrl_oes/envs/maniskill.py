"""ManiSkill3 environments for TorchRL.

:class:`ManiSkillWrapper` wraps an env built with ``gymnasium.make`` from ManiSkill;
:class:`ManiSkillEnv` builds one from its id. Both follow TorchRL's GPU-sim wrappers
(``torchrl.envs.libs.mjlab`` / ``isaac_lab``): batch size ``[num_envs]`` on the simulator's device,
explicit device / batch-size validation, tensors kept on the device (no numpy in the step), and
resets driven by TorchRL's ``"_reset"`` mask (ManiSkill's own auto-reset is never used, so there
is no double reset).

:func:`make_maniskill_env` is the one-liner most users want: it picks the GPU sim (one batched env)
or the CPU sim (one env per process, vectorised with :class:`~torchrl.envs.ParallelEnv` or
:class:`~torchrl.envs.SerialEnv`) and optionally executes action chunks with TorchRL's
:class:`~torchrl.envs.transforms.MultiAction`.
"""
from __future__ import annotations

import difflib
import functools
import importlib.util
import operator
import platform
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.tensor_specs import Bounded, Categorical, Composite, TensorSpec, Unbounded
from torchrl.data.utils import DEVICE_TYPING
from torchrl.envs.common import _EnvPostInit, _EnvWrapper
from torchrl.envs.utils import _classproperty

from torchrl_oes.envs.scenes import SceneConfig, SceneScheduler

_has_maniskill = importlib.util.find_spec("mani_skill") is not None

# tasks whose scene_reset="state" restore is checked against a seeded reset
# (tests/test_envs.py::test_state_restore_matches_seeded_reset); others warn once
STATE_RESTORE_CHECKED = frozenset({"PickCube-v1", "PullCube-v1", "PushCube-v1"})
_WARNED_STATE_RESTORE: set = set()

__all__ = ["ManiSkillWrapper", "ManiSkillEnv", "make_maniskill_env"]


def _space_to_spec(space: Any, batch_size: torch.Size, device: torch.device) -> TensorSpec:
    """A TorchRL spec for one (per-env, unbatched) gymnasium space, with the env batch prepended."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Dict):
        return Composite(
            {k: _space_to_spec(s, batch_size, device) for k, s in space.spaces.items()},
            shape=batch_size,
            device=device,
        )
    if not isinstance(space, gym.spaces.Box):
        raise TypeError(f"Unsupported ManiSkill space {space!r}: only Box and Dict are mapped.")
    shape = (*batch_size, *space.shape)
    dtype = torch.from_numpy(space.low.reshape(-1)[:0]).dtype
    if dtype == torch.bool:
        return Categorical(n=2, shape=shape, dtype=torch.bool, device=device)
    low = torch.as_tensor(space.low)
    high = torch.as_tensor(space.high)
    if torch.isfinite(low.float()).all() and torch.isfinite(high.float()).all():
        return Bounded(
            low=low.to(device).expand(shape),
            high=high.to(device).expand(shape),
            shape=shape,
            dtype=dtype,
            device=device,
        )
    return Unbounded(shape=shape, dtype=dtype, device=device)


def _registered_envs() -> dict:
    import mani_skill.envs  # noqa: F401  (registers the tasks)
    from mani_skill.utils.registration import REGISTERED_ENVS

    return REGISTERED_ENVS


def _check_env_id(env_id: str) -> None:
    envs = _registered_envs()
    if env_id not in envs:
        close = difflib.get_close_matches(env_id, list(envs), n=5)
        hint = f" Did you mean {close}?" if close else ""
        raise ValueError(
            f"Unknown ManiSkill env id {env_id!r}.{hint} "
            f"See ManiSkillEnv.available_envs for the {len(envs)} registered ids."
        )


def _env_attr(env: Any, name: str) -> Any:
    """``name`` from the outermost layer of ``env`` that sets it: a ManiSkill wrapper such as
    ``FlattenActionSpaceWrapper`` replaces ``single_action_space`` on itself, not on
    ``env.unwrapped``, and gymnasium's wrappers forward attributes through ``get_wrapper_attr``
    only (a stand-in without it is read directly)."""
    get = getattr(env, "get_wrapper_attr", None)
    return get(name) if callable(get) else getattr(env, name)


def _check_wrappers(env: Any) -> None:
    """Refuse ManiSkill's wrappers whose outputs TorchRL cannot step, wherever they sit in ``env``."""
    import gymnasium as gym

    layer = env
    while True:
        name = type(layer).__name__
        if name == "ManiSkillVectorEnv":
            raise TypeError(
                "ManiSkillWrapper expects the env returned by gymnasium.make, not a "
                "ManiSkillVectorEnv: TorchRL drives (partial) resets itself and the vector env's "
                "auto-reset would reset episodes twice. Pass vec_env._env instead."
            )
        if name == "CPUGymWrapper":
            raise TypeError(
                "ManiSkillWrapper expects the env returned by gymnasium.make, not one wrapped in "
                "ManiSkill's CPUGymWrapper: it turns the simulator's batched torch tensors into "
                "unbatched numpy arrays, which the TorchRL env cannot step. Pass the plain "
                "gym.make env (the CPUGymWrapper's .env) instead."
            )
        if not isinstance(layer, gym.Wrapper):
            return
        layer = layer.env


def _check_int(value: Any, name: str, minimum: int | None = None) -> int:
    """``value`` as an int (a numpy int too; not a bool, not ``2.0``), ``>= minimum`` when given."""
    bound = "" if minimum is None else f" >= {minimum}"
    try:
        if isinstance(value, bool):
            raise TypeError
        value = operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be an int{bound}, got {value!r}.") from None
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}.")
    return value


def _check_num_envs(num_envs: Any) -> int:
    return _check_int(num_envs, "num_envs", 1)


def _check_obs_mode(obs_mode: Any) -> None:
    """ManiSkill's own parse of ``obs_mode`` (an ``AssertionError`` deep in the task's constructor,
    after the scene is built), here as one ``ValueError`` before anything is built."""
    from mani_skill.envs.utils.observations import parse_obs_mode_to_struct

    if not isinstance(obs_mode, str):
        raise TypeError(f"obs_mode must be a str such as 'state' or 'rgb', got {obs_mode!r}.")
    try:
        parse_obs_mode_to_struct(obs_mode)
    except AssertionError as err:
        raise ValueError(f"obs_mode={obs_mode!r}: {err}") from None


def _gym_make_kwargs(
    gym_kwargs: Mapping | None,
    *,
    num_envs: int,
    sim_backend: str,
    obs_mode: str | None = None,
    control_mode: str | None = None,
    reward_mode: str | None = None,
    max_episode_steps: int | None = None,
    render_mode: str | None = None,
    from_pixels: bool = False,
    pixels_only: bool = False,
) -> dict:
    """The keyword arguments of ManiSkillEnv's ``gymnasium.make`` call: ``gym_kwargs`` plus what
    ManiSkillEnv sets itself (``sim_backend`` resolved). A ``gym_kwargs`` entry that would be
    overridden with another value is refused."""
    if obs_mode is None:
        obs_mode = "state"
        if from_pixels:
            obs_mode = "rgb" if pixels_only else "state+rgb"
    _check_obs_mode(obs_mode)
    own: dict[str, Any] = dict(num_envs=num_envs, obs_mode=obs_mode, sim_backend=sim_backend)
    for key, value in (
        ("control_mode", control_mode),
        ("reward_mode", reward_mode),
        ("max_episode_steps", max_episode_steps),
        ("render_mode", render_mode),
    ):
        if value is not None:
            own[key] = value
    make_kwargs = dict(gym_kwargs or {})
    for key, value in own.items():
        if key not in make_kwargs:
            continue
        given = make_kwargs[key]
        same = (
            _BACKEND_ALIASES.get(given, given) == value if key == "sim_backend" and isinstance(given, str)
            else isinstance(given, bool) == isinstance(value, bool) and given == value
        )
        if not same:
            raise ValueError(
                f"gym_kwargs sets {key}={given!r}, which ManiSkillEnv passes to gymnasium.make itself "
                f"({key}={value!r} here): pass {key}={given!r} as a keyword argument instead of in "
                "gym_kwargs."
            )
    make_kwargs.update(own)
    return make_kwargs


def _checked_make_kwargs(
    env_id: str,
    *,
    num_envs: Any = 1,
    sim_backend: str = "auto",
    gym_kwargs: Mapping | None = None,
    **make_args,
) -> dict:
    """What :class:`ManiSkillEnv` checks before ``gymnasium.make`` (mani_skill installed, a registered
    id, ``num_envs``, one env per process on the CPU sim, ``gym_kwargs`` and ``obs_mode``), and the
    keyword arguments of that call (``sim_backend`` resolved). ``make_args``: ``obs_mode``,
    ``control_mode``, ``reward_mode``, ``max_episode_steps``, ``render_mode``, ``from_pixels``,
    ``pixels_only``."""
    if not _has_maniskill:
        raise ImportError("mani_skill is not installed: pip install mani-skill")
    _check_env_id(env_id)
    num_envs = _check_num_envs(num_envs)
    sim_backend = _resolve_backend(sim_backend)
    if sim_backend == "physx_cpu" and num_envs != 1:
        raise ValueError(
            f"num_envs={num_envs} on ManiSkill's CPU sim: the CPU sim runs one env per "
            "process. Use ManiSkillEnv(..., num_workers=N) (a TorchRL ParallelEnv of N "
            "single-env workers) or make_maniskill_env(..., num_envs=N) (ParallelEnv / "
            "SerialEnv), or use sim_backend='physx_cuda' on a GPU."
        )
    return _gym_make_kwargs(gym_kwargs, num_envs=num_envs, sim_backend=sim_backend, **make_args)


def _flat_bool(value: Any, n: int, device: torch.device) -> torch.Tensor:
    return torch.as_tensor(value, device=device).to(torch.bool).reshape(n, 1)


def _map_obs(obs: Any) -> dict:
    if isinstance(obs, Mapping):
        return {k: _map_obs(v) for k, v in obs.items()}
    return obs


def _index_state(state: Any, idx) -> Any:
    if isinstance(state, Mapping):
        return {k: _index_state(v, idx) for k, v in state.items()}
    return state[idx]


class ManiSkillWrapper(_EnvWrapper):
    """TorchRL wrapper for a ManiSkill3 env built with ``gymnasium.make``.

    Args:
        env: the ManiSkill env (``gym.make("PickCube-v1", ...)``, optionally wrapped by
            ManiSkill's own gymnasium wrappers such as its time limit; the action and observation
            spaces are read from the outermost wrapper). Not a ``ManiSkillVectorEnv`` (its
            auto-reset would fight TorchRL's resets) nor a ``CPUGymWrapper`` (numpy outputs). A
            multi-agent task (a Dict action space) is refused: wrap it in ManiSkill's
            ``FlattenActionSpaceWrapper`` first.

    Keyword Args:
        device: must match the simulator's device (``cuda`` / ``cuda:N`` for ``physx_cuda``,
            ``cpu`` / ``cpu:0`` for the CPU sim); a mismatch raises instead of copying tensors in the
            hot path. Defaults to the env's device.
        batch_size: must be ``[num_envs]``; defaults to it.
        scenes (SceneConfig, dict, str or int): which scene each reset starts from (see
            :class:`~torchrl_oes.envs.SceneConfig`): ``"random"`` (default, a fresh scene drawn from
            the env's seeded RNG), ``"fixed"`` / an int seed (the same scene every reset), or a pool
            of K scenes cycled or drawn at random. The output carries ``"scene_id"`` (index in the
            pool, -1 for random scenes) and ``"scene_seed"``. On a batched env (GPU sim) in ``"random"`` mode ManiSkill places all
            rows of one reset call from a single seed, so those rows carry that call's seed as their
            ``"scene_seed"``: only a single-row env reproduces a random scene from its seed alone.
        scene_reset: how a scene is restored. ``"seed"`` resets ManiSkill with the scene's seed
            (exact on the CPU sim); ``"state"`` captures each scene's initial state once and
            restores it with ManiSkill's ``reset_to_env_states`` (needed on the GPU sim, where
            ManiSkill draws a batch's placements from the first seed only). ``"auto"`` (default)
            picks ``"seed"`` for ``num_envs == 1`` and ``"state"`` otherwise; ``"seed"`` with
            ``num_envs > 1`` is only accepted for ``"random"`` scenes. A restored state skips the
            task's ``_initialize_episode``: tasks that keep episode data outside the sim state
            (a goal held as a plain tensor, a progress flag: e.g. ManiSkill's ``RollBall``,
            ``PlugCharger``, ``TurnFaucet``, ``PickClutterYCB``) would keep the previous
            episode's. The restore is checked against a seeded reset for the tasks in
            ``STATE_RESTORE_CHECKED`` (the tests); any other task warns once.
        ignore_terminations: if ``True``, episodes run to the time limit whatever happens
            (``terminated`` is always ``False``), and the output carries ``"success_once"`` (the
            episode succeeded at some step so far) and ``"success_at_end"`` (it is successful now),
            as ManiSkill's evaluation reports them. Defaults to ``False``: an episode terminates on
            success or failure.
        validate_actions: check the action's shape and finiteness each step (one clear error
            instead of a simulator crash). On the GPU sim the finiteness check reads one flag back
            from the device, a host synchronisation per step (not measured here: ManiSkill's GPU
            step fetches the sim's data each step too); ``False`` skips it. Defaults to ``True``.
        worker_index / num_workers: position of this env among the workers of a
            :class:`~torchrl.envs.ParallelEnv` (CPU sim), so that cycled scene pools are spread
            evenly across workers, and unseeded workers draw different random scenes (the scene
            RNG starts from ``worker_index`` until :meth:`set_seed`). Defaults to ``0`` / ``1``.
        from_pixels: if ``True``, one camera's RGB image goes to ``"pixels"`` (uint8
            ``[*B, H, W, 3]``, as TorchRL's pixel envs write it) instead of ManiSkill's nested
            sensor entries. The env must observe that camera: ManiSkill's ``obs_mode="state+rgb"``
            (``"observation"`` is then the flat state, as in ``obs_mode="state"``) or, with
            ``pixels_only=True``, ``"rgb"``. Defaults to ``False``.
        pixels_only: with ``from_pixels``, ``"pixels"`` is the only observation (no state).
            Defaults to ``False``.
        camera: the camera ``"pixels"`` comes from (a key of ManiSkill's ``sensor_data``, e.g.
            ``"base_camera"``); defaults to the task's only camera (an error lists them when it
            has several).
        allow_done_after_reset: passed to :class:`~torchrl.envs.EnvBase`.

    Output entries (besides the observation): ``"reward"``, ``"done"``, ``"terminated"``,
    ``"truncated"``, ``"success"`` and ``"fail"`` (when the task defines them), ``"scene_id"``,
    ``"scene_seed"``, and with ``ignore_terminations`` ``"success_once"`` / ``"success_at_end"``.
    State observations go to ``"observation"``; dict observations (``rgb``, ``depth``,
    ``state_dict``, ...) keep ManiSkill's nesting (e.g. ``("sensor_data", "base_camera", "rgb")``)
    unless ``from_pixels`` maps one camera to ``"pixels"``.

    Partial steps: when TorchRL passes a ``"_step"`` mask (e.g. :class:`MultiAction` stopping
    the envs whose episode ended mid-chunk), the rows outside the mask keep their previous outputs
    and receive a zero action (a hold for delta controllers such as ``pd_ee_delta_pos``; their
    episode is over and they are reset before they count again).

    Examples:
        >>> import gymnasium as gym, mani_skill.envs
        >>> from torchrl_oes.envs import ManiSkillWrapper
        >>> env = ManiSkillWrapper(gym.make("PushCube-v1", sim_backend="cpu"), scenes=0)
        >>> td = env.rollout(3)
        >>> td["next", "success"].shape
        torch.Size([1, 3, 1])
    """

    git_url = "https://github.com/haosulab/ManiSkill"
    libname = "mani_skill"
    _lib = None

    @_classproperty
    def lib(cls):
        if cls._lib is not None:
            return cls._lib
        import mani_skill

        cls._lib = mani_skill
        return mani_skill

    @_classproperty
    def available_envs(cls) -> list[str]:
        if not _has_maniskill:
            return []
        return sorted(_registered_envs())

    def __init__(
        self,
        env: Any = None,
        *,
        device: DEVICE_TYPING | None = None,
        batch_size: torch.Size | list[int] | tuple[int, ...] | None = None,
        scenes: SceneConfig | dict | str | int | None = None,
        scene_reset: Literal["auto", "seed", "state"] = "auto",
        ignore_terminations: bool = False,
        validate_actions: bool = True,
        worker_index: int = 0,
        num_workers: int = 1,
        from_pixels: bool = False,
        pixels_only: bool = False,
        camera: str | None = None,
        allow_done_after_reset: bool = False,
        **kwargs,
    ) -> None:
        if env is None:
            raise TypeError("ManiSkillWrapper requires a ManiSkill env built with gymnasium.make.")
        import gymnasium as gym

        _check_wrappers(env)
        unwrapped = env.unwrapped
        action_space = _env_attr(env, "single_action_space")
        if isinstance(action_space, gym.spaces.Dict):  # a multi-agent task
            task = getattr(getattr(unwrapped, "spec", None), "id", None) or type(unwrapped).__name__
            raise ValueError(
                f"{task} has a Dict action space (one action per agent: {list(action_space.spaces)}), "
                "which ManiSkillWrapper does not map: TorchRL steps one action entry. Flatten it with "
                "ManiSkill's mani_skill.utils.wrappers.FlattenActionSpaceWrapper: "
                "ManiSkillWrapper(FlattenActionSpaceWrapper(gym.make(...)))."
            )
        env_device = torch.device(unwrapped.device)
        if env_device.type == "cuda" and env_device.index is None:
            env_device = torch.device("cuda", torch.cuda.current_device())
        if device is not None and _device_key(device) != _device_key(env_device):
            raise ValueError(
                f"device={torch.device(device)} does not match the ManiSkill simulator's device "
                f"{env_device}. Build the env with sim_backend='physx_cuda' for a CUDA device or omit device."
            )
        device = env_device  # cpu / cpu:0, cuda / the current cuda:N name one device
        num_envs = int(unwrapped.num_envs)
        if batch_size is None:
            batch_size = torch.Size([num_envs])
        batch_size = torch.Size(batch_size)
        # batch_size=[] (a single, unbatched env) is allowed for num_envs=1: that is what
        # SerialEnv / ParallelEnv workers use, so N CPU workers make a [N] batch, not [N, 1].
        if batch_size != torch.Size([num_envs]) and not (num_envs == 1 and batch_size == ()):
            raise ValueError(
                f"batch_size={tuple(batch_size)} does not match the ManiSkill env's "
                f"num_envs={num_envs}: pass batch_size=[{num_envs}] or omit it."
            )
        self._squeeze = batch_size == ()
        if scene_reset not in ("auto", "seed", "state"):
            raise ValueError(f"scene_reset must be 'auto', 'seed' or 'state', got {scene_reset!r}.")
        if scene_reset == "auto":
            scene_reset = "seed" if num_envs == 1 else "state"
        self._scene_config = SceneConfig.from_any(scenes)
        if scene_reset == "seed" and num_envs > 1 and self._scene_config.mode != "random":
            raise ValueError(
                f"scene_reset='seed' with num_envs={num_envs} and {self._scene_config.mode!r} "
                "scenes: ManiSkill places a batch's rows from one seed, so the rows would not start "
                "from the scenes they are labelled with. Use scene_reset='state' (or 'auto')."
            )
        env_id = getattr(getattr(unwrapped, "spec", None), "id", None)
        if (
            scene_reset == "state"
            and self._scene_config.mode != "random"
            and env_id is not None  # a registered ManiSkill task (not a stand-in)
            and env_id not in STATE_RESTORE_CHECKED
            and env_id not in _WARNED_STATE_RESTORE
        ):
            _WARNED_STATE_RESTORE.add(env_id)
            warnings.warn(
                f"scene_reset='state' on {env_id}: scenes are restored from a saved sim state, which "
                "skips the task's _initialize_episode; this is checked against a seeded reset only "
                f"for {sorted(STATE_RESTORE_CHECKED)}. A task that keeps episode data outside the sim "
                "state would keep the previous episode's.",
                stacklevel=2,
            )
        if (pixels_only or camera is not None) and not from_pixels:
            raise ValueError("pixels_only / camera are options of from_pixels=True.")
        self._from_pixels, self._pixels_only, self._camera = bool(from_pixels), bool(pixels_only), camera
        self._scene_reset = scene_reset
        self._ignore_terminations = bool(ignore_terminations)
        self._validate_actions = bool(validate_actions)
        self._worker_index = int(worker_index)
        self._num_workers = int(num_workers)
        if self._num_workers < 1 or not 0 <= self._worker_index < self._num_workers:
            raise ValueError(
                f"worker_index={worker_index} must lie in [0, num_workers={num_workers}), "
                "num_workers >= 1."
            )
        super().__init__(
            env=env,
            device=device,
            batch_size=batch_size,
            allow_done_after_reset=allow_done_after_reset,
            **kwargs,
        )

    # ------------------------------------------------------------------ construction
    def _check_kwargs(self, kwargs: dict) -> None:
        env = kwargs.get("env")
        if env is None or not hasattr(env, "unwrapped"):
            raise TypeError("Expected an 'env' keyword argument holding a ManiSkill gymnasium env.")
        base = env.unwrapped
        for attr in ("num_envs", "device", "single_action_space", "single_observation_space"):
            if not hasattr(base, attr):
                raise TypeError(
                    f"env.unwrapped has no attribute {attr!r}: expected a ManiSkill3 BaseEnv."
                )

    def _build_env(self, env: Any, **kwargs) -> Any:
        if kwargs:
            raise ValueError(f"Unsupported ManiSkillWrapper kwargs: {sorted(kwargs)}")
        return env

    def _init_env(self) -> None:
        n = self._num_rows
        total_rows = n * self._num_workers
        self._scheduler = SceneScheduler(
            self._scene_config,
            n,
            row_offset=self._worker_index * n,
            row_stride=total_rows,
            seed=self._worker_index,  # unseeded workers draw different scenes
        )
        self._scene_states: dict[int, Any] = {}
        self._scene_id = torch.full((n, 1), -1, dtype=torch.long, device=self.device)
        self._scene_seed = torch.full((n, 1), -1, dtype=torch.long, device=self.device)
        self._success_once = torch.zeros((n, 1), dtype=torch.bool, device=self.device)
        self._last_next: TensorDictBase | None = None

    @property
    def _num_rows(self) -> int:
        return 1 if self._squeeze else self.batch_size[0]

    def _make_specs(self, env: Any) -> None:
        base = env.unwrapped  # the sim (obs_mode, info); the spaces come from the outermost wrapper
        n = self.batch_size
        obs_space = _env_attr(env, "single_observation_space")
        if self._from_pixels:
            obs_spec = self._pixel_specs(obs_space, n, base)
            self._dict_obs = False
        else:
            obs_spec = _space_to_spec(obs_space, n, self.device)
            self._dict_obs = isinstance(obs_spec, Composite)
        if not self._dict_obs and not isinstance(obs_spec, Composite):
            obs_spec = Composite(observation=obs_spec, shape=n, device=self.device)
        bool_spec = Categorical(n=2, shape=(*n, 1), dtype=torch.bool, device=self.device)
        self._row_batch = torch.Size([self._num_rows])
        info = base.get_info()
        self._has_success = "success" in info
        if not self._has_success and self._ignore_terminations:
            raise ValueError(
                f"{base.spec.id if base.spec else type(base).__name__}: the task's info has no "
                f"'success' entry (it has {sorted(info)}), and ignore_terminations=True reports "
                "success_once / success_at_end from it: build it with ignore_terminations=False."
            )
        self._has_fail = "fail" in info
        if self._has_success:  # tasks without it (e.g. the DM-control ports) report no "success"
            obs_spec["success"] = bool_spec.clone()
        if self._has_fail:
            obs_spec["fail"] = bool_spec.clone()
        if self._ignore_terminations:
            obs_spec["success_once"] = bool_spec.clone()
            obs_spec["success_at_end"] = bool_spec.clone()
        obs_spec["scene_id"] = Unbounded(shape=(*n, 1), dtype=torch.long, device=self.device)
        obs_spec["scene_seed"] = Unbounded(shape=(*n, 1), dtype=torch.long, device=self.device)
        self.observation_spec = obs_spec
        action_spec = _space_to_spec(_env_attr(env, "single_action_space"), n, self.device)
        self.action_spec = action_spec
        self._action_shape = tuple(action_spec.shape)
        self.reward_spec = Unbounded(shape=(*n, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=bool_spec.clone(),
            terminated=bool_spec.clone(),
            truncated=bool_spec.clone(),
            shape=n,
            device=self.device,
        )

    def _pixel_specs(self, space: Any, n: torch.Size, base: Any) -> Composite:
        """``"pixels"`` (and the flat state as ``"observation"``) for ``from_pixels``."""
        import gymnasium as gym

        mode = getattr(base, "obs_mode", None)
        need = "'rgb'" if self._pixels_only else "'state+rgb'"
        sensors = space.spaces.get("sensor_data") if isinstance(space, gym.spaces.Dict) else None
        if sensors is None or not len(sensors.spaces):
            raise ValueError(
                f"from_pixels=True: the env (obs_mode={mode!r}) observes no camera; build it with "
                f"obs_mode={need} (ManiSkillEnv(..., from_pixels=True) does)."
            )
        cameras = list(sensors.spaces)
        camera = self._camera
        if camera is None:
            if len(cameras) > 1:
                raise ValueError(f"from_pixels=True: the task has cameras {cameras}; pick one with camera=.")
            camera = cameras[0]
        elif camera not in cameras:
            raise ValueError(f"camera={camera!r} is not one of the task's cameras {cameras}.")
        if "rgb" not in sensors[camera].spaces:
            raise ValueError(
                f"from_pixels=True: camera {camera!r} records {sorted(sensors[camera].spaces)}, no "
                f"'rgb' (obs_mode={mode!r}); build the env with obs_mode={need}."
            )
        self._camera = camera
        spec = Composite(pixels=_space_to_spec(sensors[camera]["rgb"], n, self.device), shape=n, device=self.device)
        if not self._pixels_only:
            if "state" not in space.spaces:
                raise ValueError(
                    f"from_pixels=True, pixels_only=False: the env (obs_mode={mode!r}) has no flat "
                    "state for 'observation'; build it with obs_mode='state+rgb', or pass pixels_only=True."
                )
            spec["observation"] = _space_to_spec(space["state"], n, self.device)
        return spec

    def _pixel_obs(self, obs: Mapping) -> dict:
        source = {"pixels": obs["sensor_data"][self._camera]["rgb"]}
        if not self._pixels_only:
            source["observation"] = obs["state"]
        return source

    # ------------------------------------------------------------------ helpers
    @property
    def scene_config(self) -> SceneConfig:
        return self._scene_config

    def _scene_state(self, seed: int) -> Any:
        """The initial sim state of the scene with this seed (captured once, on all rows)."""
        state = self._scene_states.get(seed)
        if state is None:
            self._env.reset(seed=int(seed))
            state = _index_state(self._env.unwrapped.get_state_dict(), slice(0, 1))
            self._scene_states[seed] = state
        return state

    def _reset_rows(self, rows: torch.Tensor, seeds: torch.Tensor) -> Any:
        n = self._num_rows
        full = rows.numel() == n
        options: dict = {} if full else {"env_idx": rows.to(self.device)}
        cfg = self._scene_config
        if self._scene_reset == "seed" or cfg.mode == "random":
            if not full and cfg.mode != "random":
                raise RuntimeError(
                    "scene_reset='seed' cannot restore per-row scenes in a partial reset of a "
                    "batched env; use scene_reset='state'."
                )
            # one seed per reset call: exact per-scene on a single env; on a batched env in
            # "random" mode it makes the draw reproducible (ManiSkill seeds a batch's placements
            # from one seed).
            seed = int(seeds[0])
            if full:
                obs, _ = self._env.reset(seed=seed, options=options)
                return obs
            # a partial reset of a batched env ("random" mode): ManiSkill's reset(seed=...) builds
            # 2 x num_envs numpy RandomStates (≈ 0.37 s at num_envs=1024, nearly every chunk when
            # episodes end at their first success). What such a reset draws from is seeded here
            # instead, as reset(seed=s) seeds it: the tasks' torch draws (the generators of the CPU
            # and of the sim's GPU, forked: the caller's streams are left as they were) and the
            # episode RandomState the scene builders draw the robot's initial joint noise from.
            # ManiSkill's enhanced_determinism draws from every row's own RandomState: seeded reset.
            unwrapped = self._env.unwrapped
            episode_rng = getattr(unwrapped, "_episode_rng", None)
            if getattr(unwrapped, "_enhanced_determinism", False) or (
                episode_rng is not None and not hasattr(episode_rng, "seed")
            ):
                obs, _ = self._env.reset(seed=seed, options=options)
                return obs
            if episode_rng is not None:
                episode_rng.seed(seed)
            cuda = [self.device] if self.device.type == "cuda" else []
            with torch.random.fork_rng(devices=cuda):
                torch.default_generator.manual_seed(seed)
                for device in cuda:  # only the generators fork_rng restores
                    torch.cuda.default_generators[device.index].manual_seed(seed)
                obs, _ = self._env.reset(options=options)
            return obs
        # state mode: capture the scenes first (this resets all rows, so do it before restoring)
        unique, inverse = torch.unique(seeds.reshape(-1).cpu(), return_inverse=True)
        states = _stack_states([self._scene_state(int(s)) for s in unique])  # one row per scene
        stacked = _gather_rows(states, inverse.to(self.device))  # each row's scene: one gather per key
        options["reset_to_env_states"] = {"env_states": stacked}
        if full:
            options["env_idx"] = torch.arange(n, device=self.device)
        obs, _ = self._env.reset(options=options)
        return obs

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if kwargs:
            # gymnasium's reset(seed=...): seeds the scene draws, then resets (as set_seed + reset
            # on one env; TorchRL's batched envs give every worker the same seed, so worker i
            # draws from seed + i, where the batched set_seed chains the workers' seeds)
            seed = kwargs.pop("seed", None)
            if kwargs:
                raise TypeError(
                    f"{type(self).__name__}.reset() got unsupported keyword arguments {sorted(kwargs)}: "
                    "scenes come from scenes= and set_seed() / reset(seed=...), and ManiSkill's reset "
                    "options (env_idx, reset_to_env_states) are driven by TorchRL's '_reset' mask."
                )
            if seed is not None:
                self._set_seed(int(seed))
        n = self._num_rows
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is not None:
            reset = reset.reshape(n).to(torch.bool)
            if not reset.any():
                return tensordict.exclude("_reset")
            rows = reset.nonzero().squeeze(-1)
        else:
            rows = torch.arange(n, device=self.device)
        ids, seeds = self._scheduler.next(rows.cpu())
        if self._scene_reset == "state" and self._scene_config.mode != "random":
            # capture missing scenes before restoring anything: capturing resets every row
            missing = [int(s) for s in torch.unique(seeds) if int(s) not in self._scene_states]
            if missing and rows.numel() < n:
                raise RuntimeError(
                    f"scene(s) {missing} were not captured before a partial reset; "
                    "this is a bug: scenes of a pool are captured at the first full reset."
                )
            if missing or not self._scene_states:
                for s in self._scene_config.pool:
                    self._scene_state(s)
        obs = self._reset_rows(rows, seeds)
        if self._scene_config.mode == "random" and n > 1:
            # ManiSkill placed every row of this call from its first seed: label them with it
            seeds = seeds[:1].repeat(seeds.numel())
        rows_d = rows.to(self.device)
        # new tensors rather than in-place writes: step outputs share them without a copy
        self._scene_id = self._scene_id.index_put((rows_d,), ids.to(self.device).view(-1, 1))
        self._scene_seed = self._scene_seed.index_put((rows_d,), seeds.to(self.device).view(-1, 1))
        self._success_once = self._success_once.index_put(
            (rows_d,), torch.zeros((), dtype=torch.bool, device=self.device)
        )
        info = self._env.unwrapped.get_info()
        td = self._make_output(obs, info)
        if self._ignore_terminations:
            # a scene already solved at reset counts for success_once from the start
            self._success_once = self._success_once | _flat_bool(info["success"], n, self.device)
        # what a row outside a later step's "_step" mask reports: a reset row its fresh episode
        # (no reward, not done), any other row its last step's output
        column = (*td.batch_size, 1)
        fresh = td.clone(recurse=False)
        fresh.update({"reward": torch.zeros(column, dtype=torch.float32, device=self.device),
                      **{k: torch.zeros(column, dtype=torch.bool, device=self.device)
                         for k in ("terminated", "truncated", "done")}})
        if self._last_next is not None and rows.numel() < n:  # a partial reset: `reset` is its mask
            fresh = _masked_merge(fresh, self._last_next, reset.to(self.device))
        self._last_next = fresh
        return td

    def _make_output(self, obs: Any, info: Mapping, **entries: torch.Tensor) -> TensorDictBase:
        """One step's (or reset's) output; ``entries`` are extra ``[rows, 1]`` columns."""
        n = self._num_rows
        if self._from_pixels:
            source = self._pixel_obs(obs)
        else:
            source = {} if self._dict_obs else {"observation": obs}
        if self._has_success:
            success = _flat_bool(info["success"], n, self.device)
            source["success"] = success
        if self._has_fail:
            source["fail"] = _flat_bool(info["fail"], n, self.device)
        if self._ignore_terminations:
            source["success_once"] = self._success_once | success
            source["success_at_end"] = success
        source["scene_id"] = self._scene_id
        source["scene_seed"] = self._scene_seed
        source.update(entries)
        if self._dict_obs:
            source.update(_map_obs(obs))
            td = TensorDict(source, batch_size=self._row_batch, device=self.device)
            return td.squeeze(0) if self._squeeze else td
        if self._squeeze:
            source = {k: v[0] for k, v in source.items()}
        # flat state obs (the hot path): every entry is a tensor of the right shape and device
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=self.device)

    def _check_action(self, action: torch.Tensor) -> torch.Tensor:
        if tuple(action.shape) != self._action_shape:
            hint = ""
            if action.ndim == len(self._action_shape) + 1 and action.shape[-1] == self._action_shape[-1]:
                hint = (
                    " It looks like an action chunk [*batch, H, action_dim]: execute chunks with "
                    "make_maniskill_env(..., chunk_size=H) or the ChunkedAction transform."
                )
            raise ValueError(
                f"ManiSkill action has shape {tuple(action.shape)}, expected "
                f"{self._action_shape} ([num_envs, action_dim]).{hint}"
            )
        if not torch.isfinite(action).all():
            bad = (~torch.isfinite(action)).reshape(action.shape[0], -1).any(-1)
            rows = bad.nonzero().squeeze(-1).tolist()
            raise ValueError(f"ManiSkill action contains NaN or inf (env rows {rows}).")
        return action

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key)
        if action.device != self.device:
            action = action.to(self.device)
        if self._validate_actions:
            action = self._check_action(action)
        if self._squeeze:
            action = action.unsqueeze(0)
        active = tensordict.get("_step", None)
        if active is not None:
            active = active.reshape(-1).to(self.device, torch.bool)
            action = torch.where(active.unsqueeze(-1), action, torch.zeros_like(action))
        obs, reward, terminated, truncated, info = self._env.step(action)
        n = self._num_rows
        truncated = _flat_bool(truncated, n, self.device)
        if self._ignore_terminations:
            terminated = torch.zeros_like(truncated)
        else:
            terminated = _flat_bool(terminated, n, self.device)
        reward = torch.as_tensor(reward, device=self.device).to(torch.float32).reshape(n, 1)
        td = self._make_output(
            obs, info, reward=reward, terminated=terminated, truncated=truncated,
            done=terminated | truncated,
        )
        if self._has_success:
            success = _flat_bool(info["success"], n, self.device)
            if active is not None:
                success = success & active.unsqueeze(-1)  # a row outside the mask is not in an episode
            self._success_once = self._success_once | success
        if active is not None and self._last_next is not None and not active.all():
            td = _masked_merge(td, self._last_next, active)
        self._last_next = td
        return td

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        self._scheduler.manual_seed(int(seed) + self._worker_index)

    def render(self, *args, **kwargs):
        """ManiSkill's ``render()`` (set ``render_mode`` when building the env)."""
        return self._env.render(*args, **kwargs)

    def to(self, device) -> ManiSkillWrapper:
        """The env on ``device``, which must be the simulator's: ManiSkill's data stays where its sim
        runs (``cuda`` for the GPU sim, ``cpu`` for the CPU sim), so a move would mix devices."""
        if _device_key(torch.device(device)) != _device_key(self.device):
            raise ValueError(
                f"{type(self).__name__}.to({str(device)!r}): the simulator's data is on {self.device}; "
                "build the env with the sim backend of that device (sim_backend='physx_cuda' for cuda) instead."
            )
        return self  # already there (cpu / cpu:0, cuda / the current cuda:N name one device)

    def __repr__(self) -> str:
        base = self._env.unwrapped
        return (
            f"{type(self).__name__}(env_id={base.spec.id if base.spec else None!r}, "
            f"num_envs={self._num_rows}, device={self.device}, "
            f"scenes={self._scene_config.mode!r}, ignore_terminations={self._ignore_terminations})"
        )


def _gather_rows(state: Any, idx: torch.Tensor) -> Any:
    """``state``'s rows ``idx`` (a state dict's tensors sit on the sim's device)."""
    if isinstance(state, Mapping):
        return {k: _gather_rows(v, idx) for k, v in state.items()}
    return state[idx.to(state.device)]  # a no-op move when they share a device


def _stack_states(states: list) -> Any:
    first = states[0]
    if isinstance(first, Mapping):
        return {k: _stack_states([s[k] for s in states]) for k in first}
    return torch.cat(states, 0)


def _masked_merge(new: TensorDictBase, old: TensorDictBase, active: torch.Tensor) -> TensorDictBase:
    """Rows in ``active`` from ``new``, the others from ``old``."""

    def pick(a, b):
        mask = active.view(active.shape[0], *([1] * (a.ndim - 1)))
        return torch.where(mask, a, b)

    return new.apply(pick, old)


class _ManiSkillEnvMeta(_EnvPostInit):
    """TorchRL's ``num_workers`` convention (as :class:`~torchrl.envs.GymEnv`'s metaclass):
    ``ManiSkillEnv(env_id, num_workers=N)`` without a ``worker_index`` returns a
    :class:`~torchrl.envs.ParallelEnv` of ``N`` workers, worker ``i`` built as
    ``ManiSkillEnv(env_id, worker_index=i, num_workers=N, ...)``."""

    def __call__(cls, *args, **kwargs):
        if "worker_index" in kwargs or "num_workers" not in kwargs:
            return super().__call__(*args, **kwargs)  # a worker placed by hand, or one env
        kwargs = dict(kwargs)
        num_workers = _check_int(kwargs.pop("num_workers"), "num_workers", 1)
        if num_workers == 1:
            return super().__call__(*args, **kwargs)
        if "batch_size" in kwargs:
            raise TypeError(
                f"ManiSkillEnv(num_workers={num_workers}) sets each worker's batch size itself (the "
                "ParallelEnv's is [num_workers] or [num_workers, num_envs]); drop batch_size."
            )
        env_id = _env_id_arg(args, kwargs)
        return _worker_env(cls, env_id, num_workers, kwargs, parallel=True)


def _env_id_arg(args: tuple, kwargs: dict) -> str:
    """The task id from ``ManiSkillEnv``'s arguments: positional, ``env_id=`` or TorchRL's
    ``env_name=`` (popped from ``kwargs``); one clear error when it is missing or given twice."""
    named = {k: kwargs.pop(k) for k in ("env_id", "env_name") if k in kwargs}
    if len(args) > 1:
        raise TypeError(f"ManiSkillEnv takes the task id as its only positional argument, got {len(args)}.")
    given = list(args) + list(named.values())
    if not given:
        raise TypeError("ManiSkillEnv needs a task id: ManiSkillEnv('PickCube-v1') (or env_name=...).")
    if len(given) > 1:
        raise TypeError(f"ManiSkillEnv got the task id more than once: {given}; give one.")
    env_id = given[0]
    if not isinstance(env_id, str):
        raise TypeError(f"The ManiSkill task id must be a str, got {env_id!r}.")
    return env_id


class ManiSkillEnv(ManiSkillWrapper, metaclass=_ManiSkillEnvMeta):
    """Build a ManiSkill3 env from its id and wrap it for TorchRL.

    Args:
        env_id: a registered ManiSkill id, e.g. ``"PickCube-v1"``; TorchRL's ``env_name=`` keyword
            is accepted too.

    Keyword Args:
        num_envs: parallel envs in the simulator. The CPU sim runs one env per process: use
            ``num_envs=1`` and vectorise with ``num_workers``, :func:`make_maniskill_env` (its
            ``num_envs``) or :class:`~torchrl.envs.ParallelEnv`. Defaults to 1.
        num_workers: as in :class:`~torchrl.envs.GymEnv`: with ``num_workers=N > 1`` (and no
            ``worker_index``) the call returns a :class:`~torchrl.envs.ParallelEnv` of ``N``
            workers, each a ``ManiSkillEnv`` built with the other arguments, batch size
            ``[N]`` (``[N, num_envs]`` when ``num_envs > 1``). Cycled scene pools are spread
            over the workers, and unseeded workers draw different scenes. Defaults to 1.
        obs_mode: ManiSkill observation mode (``"state"`` default, ``"state_dict"``, ``"rgb"``,
            ``"depth"``, ``"rgbd"``, ``"state+rgb"``, ...). With ``from_pixels=True`` it defaults to
            ``"state+rgb"`` (``"rgb"`` with ``pixels_only=True``).
        control_mode: ManiSkill controller (e.g. ``"pd_ee_delta_pos"``, ``"pd_joint_pos"``);
            defaults to the task's.
        sim_backend: ``"auto"`` (default: ``physx_cuda`` when CUDA is available, else ``cpu``),
            ``"cpu"`` / ``"physx_cpu"`` or ``"gpu"`` / ``"physx_cuda"``.
        reward_mode: ManiSkill reward mode (``"sparse"``, ``"dense"``, ``"normalized_dense"``);
            defaults to the task's.
        max_episode_steps: the time limit; defaults to the task's (50 for PickCube-v1 — shorter
            than many motion-planning demos).
        render_mode: ManiSkill render mode (e.g. ``"rgb_array"``).
        gym_kwargs: extra keyword arguments for ``gymnasium.make``; not the ones set by the
            arguments above (``obs_mode``, ``num_envs``, ``sim_backend``, ...) unless equal.
        **kwargs: :class:`ManiSkillWrapper` options (``scenes``, ``scene_reset``,
            ``ignore_terminations``, ``device``, ...).

    Examples:
        >>> from torchrl_oes.envs import ManiSkillEnv
        >>> env = ManiSkillEnv("PushCube-v1", sim_backend="cpu", scenes={"mode": "pool", "num_scenes": 5})
        >>> env.reset()["scene_id"]
        tensor([[0]])
        >>> env = ManiSkillEnv("PushCube-v1", sim_backend="cpu", num_workers=2)  # a ParallelEnv
        >>> env.batch_size
        torch.Size([2])
    """

    def __init__(
        self,
        env_id: str | None = None,
        *,
        env_name: str | None = None,
        num_envs: int = 1,
        obs_mode: str | None = None,
        control_mode: str | None = None,
        sim_backend: str = "auto",
        reward_mode: str | None = None,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        gym_kwargs: dict | None = None,
        **kwargs,
    ) -> None:
        import gymnasium as gym

        named = {} if env_name is None else {"env_name": env_name}
        env_id = _env_id_arg(() if env_id is None else (env_id,), named)
        make_kwargs = _checked_make_kwargs(
            env_id,
            num_envs=num_envs,
            sim_backend=sim_backend,
            gym_kwargs=gym_kwargs,
            obs_mode=obs_mode,
            control_mode=control_mode,
            reward_mode=reward_mode,
            max_episode_steps=max_episode_steps,
            render_mode=render_mode,
            from_pixels=kwargs.get("from_pixels", False),
            pixels_only=kwargs.get("pixels_only", False),
        )
        self._env_id = env_id
        env = gym.make(env_id, **make_kwargs)
        super().__init__(env=env, **kwargs)

    @property
    def env_id(self) -> str:
        return self._env_id

    @property
    def env_name(self) -> str:
        """The task id under TorchRL's name for it (as :class:`~torchrl.envs.GymEnv`'s)."""
        return self._env_id


def physx_gpu_library() -> tuple[Path, bool]:
    """Where SAPIEN loads its PhysX GPU library from, and whether the GPU sim can start now.

    ManiSkill's GPU sim (``physx_cuda``) needs ``libPhysXGpu_64.so``, which SAPIEN does not ship
    in its wheel: ``sapien.physx.enable_gpu()`` downloads it from GitHub into
    ``~/.sapien/physx/<physx version>/`` the first time. On a machine that can't reach GitHub
    that download fails (or hangs) in the middle of env construction. Returns ``(path, ready)``:
    ``ready`` is true when GPU PhysX is already enabled in this process or the file is there.
    """
    import sapien.physx as physx

    if platform.system() == "Windows":
        name = "PhysXGpu_64.dll"
    else:
        name = "libPhysXGpu_64.so"
    path = Path.home() / ".sapien" / "physx" / physx.version() / name
    return path, bool(physx.is_gpu_enabled() or path.exists())


def _check_gpu_sim() -> None:
    if not torch.cuda.is_available():
        raise ValueError("sim_backend='physx_cuda' needs CUDA, and torch.cuda.is_available() is False.")
    path, ready = physx_gpu_library()
    if not ready:
        raise RuntimeError(
            f"sim_backend='physx_cuda': SAPIEN's PhysX GPU library is missing ({path}). SAPIEN "
            "downloads it from GitHub (github.com/sapien-sim/physx-precompiled, release "
            f"{path.parent.name}, linux-so.zip) on first use; this machine has no copy, so the "
            f"download would run now. Unzip that release into {path.parent} (e.g. copied from a "
            "machine with internet access), or use sim_backend='cpu'."
        )


_BACKEND_ALIASES = {"cpu": "physx_cpu", "physx_cpu": "physx_cpu", "gpu": "physx_cuda",
                    "cuda": "physx_cuda", "physx_cuda": "physx_cuda"}


def _resolve_backend(sim_backend: str) -> str:
    aliases = _BACKEND_ALIASES
    if sim_backend == "auto":
        if not torch.cuda.is_available():
            return "physx_cpu"
        path, ready = physx_gpu_library()
        if not ready:
            warnings.warn(
                f"sim_backend='auto': CUDA is available but SAPIEN's PhysX GPU library is not "
                f"({path}); using the CPU sim. See physx_gpu_library().",
                stacklevel=3,
            )
            return "physx_cpu"
        return "physx_cuda"
    if sim_backend not in aliases:
        raise ValueError(
            f"sim_backend must be 'auto', 'cpu' or 'physx_cuda', got {sim_backend!r}."
        )
    resolved = aliases[sim_backend]
    if resolved == "physx_cuda":
        _check_gpu_sim()
    return resolved


def _device_key(device: torch.device) -> tuple[str, int]:
    """``(type, index)`` with the index filled in: ``cuda`` is the current CUDA device, as ``cuda:0``."""
    device = torch.device(device)
    if device.index is not None:
        return device.type, device.index
    if device.type == "cuda" and torch.cuda.is_available():
        return device.type, torch.cuda.current_device()
    return device.type, 0


def _sim_device(sim_backend: str) -> torch.device:
    """The torch device of ``sim_backend``'s data (``cuda`` for the GPU sim), resolved as
    :func:`_resolve_backend` does (a missing GPU sim fails here)."""
    return torch.device("cuda" if _resolve_backend(sim_backend) == "physx_cuda" else "cpu")


# the ManiSkillEnv arguments _checked_make_kwargs reads
_CHECKED_ARGS = ("num_envs", "sim_backend", "gym_kwargs", "obs_mode", "control_mode", "reward_mode",
                 "max_episode_steps", "render_mode", "from_pixels", "pixels_only")


def _make_worker(
    cls: type, env_id: str, worker_index: int, num_workers: int, kwargs: dict
) -> ManiSkillEnv:
    # single-env workers are unbatched: the batched env stacks them into [num_workers]
    batch = {"batch_size": []} if kwargs.get("num_envs", 1) == 1 else {}
    return cls(env_id, worker_index=worker_index, num_workers=num_workers, **batch, **kwargs)


def _worker_env(
    cls: type,
    env_id: str,
    num_workers: int,
    kwargs: dict,
    *,
    parallel: bool = True,
    mp_start_method: str | None = None,
):
    """``num_workers`` ``cls`` envs in a :class:`~torchrl.envs.ParallelEnv` (or ``SerialEnv``),
    worker ``i`` told its place; what each worker would refuse is checked here once first (the
    workers start lazily, where an error surfaces late and from a subprocess)."""
    from torchrl.envs import ParallelEnv, SerialEnv

    checked = {k: kwargs[k] for k in _CHECKED_ARGS if k in kwargs}
    kwargs = dict(kwargs, sim_backend=_checked_make_kwargs(env_id, **checked)["sim_backend"])
    fns = [
        functools.partial(_make_worker, cls, env_id, i, num_workers, kwargs)
        for i in range(num_workers)
    ]
    if not parallel:
        return SerialEnv(num_workers, fns)
    penv_kwargs = {} if mp_start_method is None else {"mp_start_method": mp_start_method}
    return ParallelEnv(num_workers, fns, **penv_kwargs)


def make_maniskill_env(
    env_id: str,
    *,
    num_envs: int = 1,
    sim_backend: str = "auto",
    chunk_size: int | None = None,
    parallel: bool = True,
    seed: int | None = None,
    mp_start_method: str | None = None,
    **kwargs,
):
    """A ready-to-collect ManiSkill env: GPU-batched or CPU-vectorised, optionally chunked.

    Args:
        env_id: the ManiSkill task id.

    Keyword Args:
        num_envs: number of parallel envs. On the GPU sim one :class:`ManiSkillEnv` batches them;
            on the CPU sim they are ``num_envs`` single-env workers in a
            :class:`~torchrl.envs.ParallelEnv` (``parallel=True``) or
            :class:`~torchrl.envs.SerialEnv`. Either way the batch size is ``[num_envs]``.
        sim_backend: see :class:`ManiSkillEnv`.
        chunk_size: when set, one step executes an action chunk ``[num_envs, H, action_dim]``
            through TorchRL's :class:`~torchrl.envs.transforms.MultiAction`; an env whose episode
            ends mid-chunk stops executing it (no action runs into the next episode) and reports
            that step's ``success`` / ``done``. Rewards are summed over the executed steps.
        parallel: ``ParallelEnv`` (default) or ``SerialEnv`` for the CPU sim with several envs.
        seed: seeds the env (scene draws) when given.
        **kwargs: forwarded to :class:`ManiSkillEnv`.
    """
    from torchrl.envs import TransformedEnv

    from torchrl_oes.envs.chunking import ChunkedAction

    if not _has_maniskill:
        raise ImportError("mani_skill is not installed: pip install mani-skill")
    num_envs = _check_num_envs(num_envs)
    placed = sorted(k for k in ("worker_index", "num_workers") if k in kwargs)
    if placed:
        raise TypeError(
            f"make_maniskill_env sets {placed} itself (one per CPU worker): give num_envs=N instead."
        )
    backend = _resolve_backend(sim_backend)
    if backend == "physx_cuda" or num_envs == 1:
        env = ManiSkillEnv(env_id, num_envs=num_envs, sim_backend=backend, **kwargs)
    else:
        env = _worker_env(
            ManiSkillEnv,
            env_id,
            num_envs,
            dict(kwargs, sim_backend=backend),
            parallel=parallel,
            mp_start_method=mp_start_method,
        )
    if chunk_size is not None:
        env = TransformedEnv(env, ChunkedAction(chunk_size))
    if seed is not None:
        env.set_seed(seed)
    return env
