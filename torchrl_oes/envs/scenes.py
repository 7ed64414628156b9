"""Scene control for ManiSkill resets: a fixed scene, a pool of K scenes, or fresh random scenes.

A *scene* is the initial state a ManiSkill task draws at reset (object placements, goal). It is
named by the seed that generates it, so ``scene_seed=s`` means "the scene ManiSkill draws for
``reset(seed=s)``". The paper's settings map onto :class:`SceneConfig` as:

- "fixed scene": ``SceneConfig(mode="fixed", seed=s)``: every reset returns the same scene;
- "50 random placements": ``SceneConfig(mode="pool", seed=s, num_scenes=50, order="random")``:
  each reset draws one of the 50 scenes ``s, s+1, ..., s+49`` (or cycles them with
  ``order="cycle"``);
- fresh scenes: ``SceneConfig(mode="random")``: each reset draws a new scene seed from the env's
  RNG (reproducible from :meth:`~torchrl.envs.EnvBase.set_seed`).
"""
from __future__ import annotations

import numbers

from dataclasses import dataclass, field
from typing import Literal, Sequence

import torch

SceneMode = Literal["fixed", "pool", "random"]

_MAX_SEED = 2**31 - 1


@dataclass
class SceneConfig:
    """Which scene each reset starts from.

    Keyword Args:
        mode: ``"fixed"`` (one scene), ``"pool"`` (K scenes) or ``"random"`` (a fresh scene each
            reset). Defaults to ``"random"``.
        seed: the seed of the fixed scene, or the first seed of the pool. Defaults to 0.
        num_scenes: K, the pool size (``mode="pool"`` only). Defaults to 50.
        seeds: explicit pool seeds; overrides ``seed`` / ``num_scenes`` when given.
        order: ``"cycle"`` (scene 0, 1, ..., K-1, 0, ...) or ``"random"`` (uniform draw, seeded)
            for pools. Defaults to ``"cycle"``.
    """

    mode: SceneMode = "random"
    seed: int = 0
    num_scenes: int = 50
    seeds: Sequence[int] | None = None
    order: Literal["cycle", "random"] = "cycle"
    _pool: list[int] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.mode not in ("fixed", "pool", "random"):
            raise ValueError(
                f"SceneConfig.mode must be 'fixed', 'pool' or 'random', got {self.mode!r}."
            )
        if self.order not in ("cycle", "random"):
            raise ValueError(
                f"SceneConfig.order must be 'cycle' or 'random', got {self.order!r}."
            )
        for name in ("seed", "num_scenes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise TypeError(f"SceneConfig.{name} must be an int, got {value!r}.")
        if self.seeds is not None:
            if self.mode != "pool":
                raise ValueError(
                    f"SceneConfig.seeds={self.seeds!r} lists a pool's seeds, but mode={self.mode!r}: "
                    "use mode='pool' (or drop seeds)."
                )
            if isinstance(self.seeds, (str, bytes)) or not all(
                isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in self.seeds
            ):
                raise TypeError(f"SceneConfig.seeds must be a sequence of int seeds, got {self.seeds!r}.")
        if self.mode == "fixed":
            self._pool = [int(self.seed)]
        elif self.mode == "pool":
            if self.seeds is not None:
                self._pool = [int(s) for s in self.seeds]
            else:
                if int(self.num_scenes) < 1:
                    raise ValueError(
                        f"SceneConfig.num_scenes must be >= 1 for a pool, got {self.num_scenes}."
                    )
                self._pool = [int(self.seed) + k for k in range(int(self.num_scenes))]
            if not self._pool:
                raise ValueError("SceneConfig.seeds is empty: a scene pool needs at least one seed.")
        for s in self._pool:
            if not 0 <= s <= _MAX_SEED:
                raise ValueError(f"scene seeds must lie in [0, 2**31 - 1], got {s}.")

    @classmethod
    def from_any(cls, scenes: SceneConfig | dict | str | int | None) -> SceneConfig:
        """Build a config from a config, a dict, a mode name, or an int (= a fixed scene seed)."""
        if scenes is None:
            return cls()
        if isinstance(scenes, SceneConfig):
            return scenes
        if isinstance(scenes, bool):
            raise TypeError("scenes must be a SceneConfig, dict, mode string or int seed, got a bool.")
        if isinstance(scenes, int):
            return cls(mode="fixed", seed=scenes)
        if isinstance(scenes, str):
            return cls(mode=scenes)  # type: ignore[arg-type]
        if isinstance(scenes, dict) or hasattr(scenes, "items"):
            return cls(**dict(scenes))
        raise TypeError(
            f"scenes must be a SceneConfig, dict, mode string or int seed, got {type(scenes).__name__}."
        )

    @property
    def pool(self) -> list[int]:
        """The scene seeds of a fixed scene or pool (empty for ``mode="random"``)."""
        return list(self._pool)


class SceneScheduler:
    """Hands out ``(scene_id, scene_seed)`` at each reset of one env row.

    Rows are the ``num_envs`` rows of a batched env (GPU sim), or the single row of a CPU env in
    worker ``worker_index`` of ``num_workers``: with ``order="cycle"`` worker / row ``i`` starts at
    scene ``i`` and advances by the total number of rows ``N``. Rows that reset in lock step (an
    evaluation running every episode to the time limit) then cover the K scenes evenly, but row
    ``i`` only ever visits the scenes ``≡ i (mod gcd(N, K))`` (with ``N = 2``, ``K = 50``: row 0
    the even ones): where episodes end at different times (at the first success), the scenes of
    the faster rows come up more often. ``order="random"`` (the Online-ES recipe's training
    default) draws every row's scene from the whole pool.
    """

    def __init__(
        self,
        config: SceneConfig,
        num_rows: int,
        *,
        row_offset: int = 0,
        row_stride: int | None = None,
        seed: int = 0,
    ) -> None:
        self.config = config
        self.num_rows = int(num_rows)
        self.row_offset = int(row_offset)
        self.row_stride = int(row_stride if row_stride is not None else num_rows)
        self._counts = torch.zeros(self.num_rows, dtype=torch.long)
        self.generator = torch.Generator().manual_seed(int(seed))

    def manual_seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))
        self._counts.zero_()

    def next(self, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Scene ids and seeds for the rows being reset (CPU int64 tensors)."""
        rows = rows.to("cpu", torch.long)
        cfg = self.config
        if cfg.mode == "random":
            seeds = torch.randint(0, _MAX_SEED, (rows.numel(),), generator=self.generator)
            return torch.full_like(seeds, -1), seeds
        pool = torch.as_tensor(cfg.pool, dtype=torch.long)
        if cfg.mode == "fixed" or cfg.order == "random":
            if cfg.mode == "fixed":
                ids = torch.zeros(rows.numel(), dtype=torch.long)
            else:
                ids = torch.randint(0, len(pool), (rows.numel(),), generator=self.generator)
        else:
            position = self.row_offset + rows + self._counts[rows] * self.row_stride
            ids = position % len(pool)
        self._counts[rows] += 1
        return ids, pool[ids]

    def state_dict(self) -> dict:
        return {"counts": self._counts.clone(), "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self._counts.copy_(state["counts"])
        self.generator.set_state(state["generator"])
