"""Ω: whole-trajectory, success-dominated, on-policy sampling from a TorchRL replay buffer."""
from __future__ import annotations

import itertools
import math
import warnings
import weakref
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import is_tensor_collection
from tensordict.utils import NestedKey, unravel_key
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage, TensorStorage

__all__ = ["OmegaFillTimeout", "OmegaNotReady", "SuccessRatioSampler"]


class OmegaNotReady(RuntimeError):
    """Ω cannot be filled yet: keep collecting (not a bug).

    Attributes:
        num_successes (int): complete, fresh successful trajectories available.
        num_failures (int): complete, fresh failed trajectories available.
        num_incomplete (int): trajectories still running (no ``done`` yet).
        needed_successes (int): successes required with the failures at hand.
    """

    def __init__(
        self,
        message: str,
        *,
        num_successes: int = 0,
        num_failures: int = 0,
        num_incomplete: int = 0,
        needed_successes: int = 0,
    ) -> None:
        super().__init__(message)
        self.num_successes = num_successes
        self.num_failures = num_failures
        self.num_incomplete = num_incomplete
        self.needed_successes = needed_successes


class OmegaFillTimeout(RuntimeError):
    """Too many episodes completed without Ω ever filling (successes never came)."""


def _add_pair_members(members: dict[int, set[int]], pairs, tids) -> None:
    """Records that trajectory ``tids[i]`` ran under mirrored pair id ``pairs[i]``."""
    for pid, tid in zip(pairs, tids):
        members.setdefault(pid, set()).add(tid)


class SuccessRatioSampler(Sampler):
    r"""Samples the Online-ES buffer Ω: whole, complete, fresh trajectories with ``|S| > 2|F|``.

    Use it in a plain TorchRL replay buffer over a 1-D storage of chunks (one collector step
    = one chunk); ``batch_size`` counts **trajectories** and must equal ``num_trajectories``::

        rb = ReplayBuffer(storage=LazyTensorStorage(N), sampler=SuccessRatioSampler(), batch_size=10)
        rb.extend(collector_batch.reshape(-1))
        if rb.can_sample():
            omega = rb.sample()   # every chunk of the selected trajectories, with "feedback"

    **Trajectories.** Chunks are grouped by ``traj_key`` (``("collector", "traj_ids")``, written by
    TorchRL collectors) and ordered by write order. A trajectory is *complete* when its last
    stored chunk has ``done_key`` set; its outcome is ``success_key`` at that chunk. Trajectories
    may span several ``extend`` calls; incomplete ones are never returned. A trajectory whose first
    chunks were overwritten by the (circular) storage while it was waiting is dropped -- size the
    storage for ``num_envs × max_chunks_per_episode × (max_staleness + 2)`` chunks or more.

    **Ratio.** ``num_trajectories = n`` and ``success_fraction`` give the target counts
    ``n_S = round(n · success_fraction)``, ``n_F = n - n_S``; ``n_S > 2 n_F`` (the paper's hard
    constraint ``|S| > 2|F|``) is checked at construction. Ω takes the most recent ``n_F``
    failures (fewer if fewer exist) and fills the rest with the most recent successes, so
    ``|S| > 2|F|`` always holds and successes stand in for missing failures (a strong policy gives
    ``10:0``), never the other way round. "Most recent" is the write order of a trajectory's last
    chunk (ties within one ``extend`` broken by storage position).

    **On-policy.** Returned trajectories are consumed (never returned again). Each chunk carries a
    policy version: read from ``version_key`` when given (e.g. ``("next", "policy_version")``, written
    by ``Collector(track_policy_version=True)`` / TorchRL's :class:`~torchrl.envs.transforms.PolicyVersion`:
    the ``"next"`` entry is the version that ran the step, while the root one is the previous
    step's and lags by one step after each update; keep :attr:`policy_version` in step with the
    collector's, e.g. ``sampler.update_policy_version(collector.policy_version)``), else stamped at ``extend`` time with :attr:`policy_version`, which the training loop bumps with
    :meth:`update_policy_version` after every optimizer step. A complete trajectory whose oldest
    chunk is more than ``max_staleness`` versions old is dropped. The default ``1`` keeps
    episodes that were in flight across one update (their first chunks come from the previous
    policy) and discards anything older; ``0`` is strictly on-policy. Note that ``1`` also keeps
    episodes run *entirely* by the previous policy that the last Ω did not take: the failures
    collected beyond ``n_F`` while successes were still being gathered. When the success rate
    jumps after an update, they fill the next Ω's failure slots (measured on the PullCube-v1 pool
    with ``|Ω| = 2,500``: 230-270 of update 2's 500 failures; the loss's ``drift`` metric, ~0 on fresh
    data, shows them). Use ``0`` where that matters, or ``in_flight_only=True``: it keeps the
    episodes that were still running when the policy was updated (their last chunk comes from the
    current policy; older chunks are bounded by ``max_staleness``) and drops every trajectory that
    had already finished under an older policy. With ``mirrored=True`` a pair is in flight while
    either member is, so a member that finished before the update stays with its partner.

    **Feedback.** The sampler's ``info`` carries ``feedback_key`` per chunk (``J`` of its
    trajectory: ``+1/-1`` with ``feedback="failure_aware"``, ``1/0`` with ``"success_only"``), the
    TorchRL channel through which samplers emit per-sample entries (e.g. ``SliceSampler``'s
    ``("next", "truncated")``): :class:`~torchrl.data.TensorDictReplayBuffer` writes it into the
    batch, and the sampler also writes it in its ``_set_sample_names`` hook so that a plain
    :class:`~torchrl.data.ReplayBuffer` returns it too. The sampled chunks are contiguous per
    trajectory, in time order; each trajectory ends on its stored ``("next", "done")`` (and
    ``"terminated"`` / ``"truncated"``) and keeps its ``traj_key``.

    **Mirrored pairs.** With ``mirrored=True`` (antithetic noise from
    ``TrajectoryPerturbation(mirrored=True)``), trajectories sharing a ``pair_key`` value (the
    transform gives rows ``2i``/``2i+1`` the same id when they were reset together) are selected
    or skipped together; a group is eligible once all its members are complete. A trajectory whose
    partner was reset at another time has its own id and forms a group of one.

    **Stalling.** :meth:`sample` raises :class:`OmegaNotReady` (with the counts) when Ω can't be
    filled; :meth:`can_sample` returns ``False`` instead. If more than
    ``max_episodes_without_fill`` episodes complete without Ω filling, both raise
    :class:`OmegaFillTimeout`.

    Args:
        num_trajectories (int, optional): ``|Ω|``. Defaults to ``10``.
        success_fraction (float, optional): target share of successes, in ``(0, 1]``.
            Defaults to ``0.8`` (8:2).

    Keyword Args:
        feedback (str, optional): ``"failure_aware"`` (default) or ``"success_only"``.
        max_staleness (int, optional): see above; ``None`` disables the check. Defaults to ``1``.
        in_flight_only (bool, optional): drop trajectories that finished before the last
            :meth:`update_policy_version` (see above). Defaults to ``False``.
        mirrored (bool, optional): keep mirrored pairs together. Defaults to ``False``.
        max_episodes_without_fill (int, optional): see above; ``None`` disables it.
            Defaults to ``1000``.
        traj_key (NestedKey, optional): defaults to ``("collector", "traj_ids")``.
        done_key (NestedKey, optional): defaults to ``("next", "done")``.
        success_key (NestedKey, optional): defaults to ``("next", "success")``.
        version_key (NestedKey, optional): per-chunk policy version in the data (with TorchRL's
            ``Collector(track_policy_version=True)``: ``("next", "policy_version")``); ``None``
            (default) stamps versions at ``extend`` time.
        pair_key (NestedKey, optional): mirrored-pair id. Defaults to ``"mirror_pair_id"``.
        feedback_key (NestedKey, optional): output key of ``J``. Defaults to ``"feedback"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> from torchrl_oes.data import SuccessRatioSampler
        >>> sampler = SuccessRatioSampler(num_trajectories=4, success_fraction=0.75)
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(100), sampler=sampler, batch_size=4)
        >>> # 6 trajectories of 2 chunks; trajectories 1 and 3 fail
        >>> traj = torch.arange(6).repeat_interleave(2)
        >>> done = torch.tensor([False, True] * 6)
        >>> success = done & ~((traj == 1) | (traj == 3))
        >>> data = TensorDict(
        ...     {"collector": {"traj_ids": traj}, "next": {"done": done[:, None],
        ...      "success": success[:, None]}}, batch_size=[12])
        >>> _ = rb.extend(data)
        >>> omega = rb.sample()
        >>> omega["collector", "traj_ids"].tolist()
        [2, 2, 3, 3, 4, 4, 5, 5]
        >>> omega["feedback"].tolist()
        [1.0, 1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 1.0]
        >>> rb.can_sample()  # 0, 1 left: not enough for another Ω
        False
        >>> sampler.update_policy_version()  # after the optimizer step
        1
    """

    # Omega depends on the policy version and the data at the moment it is drawn: a replay buffer
    # built with prefetch=N must not draw the next one ahead, before the update it follows
    # (TorchRL's prefetch queue is bounded by this count).
    _remaining_batches = 0

    def __init__(
        self,
        num_trajectories: int = 10,
        success_fraction: float = 0.8,
        *,
        feedback: Literal["failure_aware", "success_only"] = "failure_aware",
        max_staleness: int | None = 1,
        in_flight_only: bool = False,
        mirrored: bool = False,
        max_episodes_without_fill: int | None = 1000,
        traj_key: NestedKey = ("collector", "traj_ids"),
        done_key: NestedKey = ("next", "done"),
        success_key: NestedKey = ("next", "success"),
        version_key: NestedKey | None = None,
        pair_key: NestedKey = "mirror_pair_id",
        feedback_key: NestedKey = "feedback",
    ) -> None:
        if isinstance(num_trajectories, bool) or int(num_trajectories) != num_trajectories:
            raise ValueError(f"num_trajectories must be an int, got {num_trajectories!r}.")
        num_trajectories = int(num_trajectories)
        if num_trajectories < 1:
            raise ValueError(f"num_trajectories must be >= 1, got {num_trajectories}.")
        if not (0.0 < float(success_fraction) <= 1.0):
            raise ValueError(f"success_fraction must be in (0, 1], got {success_fraction!r}.")
        n_s = int(math.floor(num_trajectories * float(success_fraction) + 0.5))
        n_f = num_trajectories - n_s
        if not n_s > 2 * n_f:
            ok = [
                f
                for f in (1.0, 0.9, 0.8, 0.75)
                if (lambda s: s > 2 * (num_trajectories - s))(
                    int(math.floor(num_trajectories * f + 0.5))
                )
            ]
            raise ValueError(
                f"SuccessRatioSampler: num_trajectories={num_trajectories} with "
                f"success_fraction={success_fraction} targets {n_s} successes and {n_f} failures, "
                f"which violates the Online-ES constraint |S| > 2|F|. Raise success_fraction "
                f"(e.g. one of {ok}) or change num_trajectories."
            )
        if feedback not in ("failure_aware", "success_only"):
            raise ValueError(
                f"feedback must be 'failure_aware' or 'success_only', got {feedback!r}."
            )
        if max_staleness is not None and (
            isinstance(max_staleness, bool)
            or int(max_staleness) != max_staleness
            or max_staleness < 0
        ):
            raise ValueError(f"max_staleness must be an int >= 0 or None, got {max_staleness!r}.")
        if not isinstance(in_flight_only, bool):
            raise ValueError(f"in_flight_only must be a bool, got {in_flight_only!r}.")
        if max_episodes_without_fill is not None and (
            isinstance(max_episodes_without_fill, bool)
            or int(max_episodes_without_fill) != max_episodes_without_fill
            or max_episodes_without_fill < 1
        ):
            raise ValueError(
                "max_episodes_without_fill must be an int >= 1 or None, got "
                f"{max_episodes_without_fill!r}."
            )
        if mirrored and num_trajectories % 2:
            raise ValueError(
                f"SuccessRatioSampler(mirrored=True) takes whole pairs: num_trajectories={num_trajectories} "
                "is odd, so Omega could only fill with a pair split by a reset. Use an even num_trajectories."
            )
        self.num_trajectories = num_trajectories
        self.success_fraction = float(success_fraction)
        self.num_successes_target = n_s
        self.num_failures_target = n_f
        self.feedback = feedback
        self.max_staleness = None if max_staleness is None else int(max_staleness)
        self.in_flight_only = in_flight_only
        self.mirrored = bool(mirrored)
        self.max_episodes_without_fill = (
            None if max_episodes_without_fill is None else int(max_episodes_without_fill)
        )
        self.traj_key = unravel_key(traj_key)
        self.done_key = unravel_key(done_key)
        self.success_key = unravel_key(success_key)
        self.version_key = None if version_key is None else unravel_key(version_key)
        self.pair_key = unravel_key(pair_key)
        self.feedback_key = unravel_key(feedback_key)
        self._policy_version = 0
        self._pending = None
        self._empty()

    # ------------------------------------------------------------------ versions
    @property
    def policy_version(self) -> int:
        """The current (learner) policy version; staleness = ``policy_version - chunk version``."""
        return self._policy_version

    def update_policy_version(self, version: int | None = None) -> int:
        """Bumps (``version=None``) or sets the policy version. Call after each optimizer step."""
        self._policy_version = self._policy_version + 1 if version is None else int(version)
        return self._policy_version

    _COUNTERS = ("num_consumed", "num_dropped_stale", "num_dropped_broken")

    def counters(self) -> dict[str, int]:
        """The running totals (trajectories returned, dropped as stale, dropped as broken): what a
        training loop that saves its own state, not the buffer's, carries over a resume (the
        storage-bound part of :meth:`state_dict` would not match a new buffer)."""
        return {name: int(getattr(self, f"_{name}")) for name in self._COUNTERS}

    def load_counters(self, counters: Mapping[str, int]) -> None:
        """Sets the totals of :meth:`counters` (e.g. after a resume); missing names stay as they are."""
        for name in self._COUNTERS:
            if name in counters:
                setattr(self, f"_{name}", int(counters[name]))

    def discard_stored(self) -> int:
        """Makes every trajectory with a chunk stored so far ineligible: it is never returned.

        For a training loop that rejects the policy which collected them (e.g.
        :class:`~torchrl_oes.online_es.SuccessStepCheck` backtracking a step): the policy version
        jumps past ``max_staleness``, so those trajectories -- and episodes still running, whose
        first chunks are already stored -- are dropped as stale; trajectories that start after
        the call are eligible as usual. Returns the new policy version. Needs a bounded
        ``max_staleness`` (with ``None`` nothing is ever stale). With ``version_key`` (versions
        read from the data) the version stays and every trajectory with a chunk written before
        the call is dropped instead.
        """
        if self.version_key is not None:
            # versions come from the data (the collector's counter): jumping the sampler's version
            # would leave it ahead of every later chunk; drop by write order instead
            self._discard_before = self._write_count
            return self._policy_version
        if self.max_staleness is None:
            raise ValueError(
                "SuccessRatioSampler.discard_stored needs a bounded max_staleness (it drops the "
                "stored trajectories as stale); this sampler has max_staleness=None."
            )
        return self.update_policy_version(self._policy_version + int(self.max_staleness) + 1)

    def forget_running(self) -> int:
        """Forgets the trajectories that were running at the last ``rb.empty()``.

        ``rb.empty()`` keeps them as broken: what the same collector adds under their ids
        afterwards lacks their first chunks and is dropped until their done chunk. A collector
        started afresh after the empty (TorchRL's ``Collector`` numbers its trajectories from 0)
        reuses those ids for new, whole episodes: call this right after ``rb.empty()``, before
        the new collector writes, so that they are not dropped. Returns how many ids it forgot.

        Raises:
            RuntimeError: when something was written since the empty (those chunks may already be
                tails of the broken trajectories).
        """
        if self._write_count:
            raise RuntimeError(
                f"SuccessRatioSampler.forget_running: {self._write_count} chunks were written since "
                "the buffer was emptied; call it right after rb.empty(), before the new collector "
                "writes."
            )
        forgotten = len(self._broken_ids)
        self._broken_ids.clear()
        self._broken_pairs.clear()
        self._num_dropped_broken = 0
        return forgotten

    # ------------------------------------------------------------------ write hooks
    def _grow(self, size: int) -> None:
        cur = self._stamp.numel()
        if size <= cur:
            return
        new = max(size, 2 * cur)
        pad = new - cur
        self._stamp = torch.cat([self._stamp, torch.full((pad,), -1, dtype=torch.long)])
        self._version = torch.cat([self._version, torch.zeros(pad, dtype=torch.long)])
        self._live = torch.cat([self._live, torch.zeros(pad, dtype=torch.bool)])

    def extend(self, index: torch.Tensor) -> None:
        index_ndim = index.ndim if isinstance(index, torch.Tensor) else None
        if isinstance(index, tuple) or (index_ndim is not None and index_ndim > 1):
            # a storage with ndim > 1 (LazyTensorStorage(n, ndim=2)) hands its writes as index
            # tuples or [N, ndim] tensors; each element must be one chunk
            raise ValueError(
                "SuccessRatioSampler needs a 1-D storage of chunks: build it with ndim=1 (the "
                "default, e.g. LazyTensorStorage(n)) and extend the buffer with data.reshape(-1)."
            )
        index = torch.as_tensor(index, dtype=torch.long).reshape(-1).cpu()
        if not index.numel():
            return
        self._grow(int(index.max()) + 1)
        n = index.numel()
        if not self._warned_unscanned and (
            bool((self._live[index] & (self._stamp[index] >= self._checked_write_count)).any())
            or torch.unique(index).numel() < n  # one extend larger than the storage: it overwrote itself
        ):
            # chunks overwritten before any scan saw them: a trajectory that lost its first
            # chunks this way can't be told from a whole one
            self._warned_unscanned = True
            warnings.warn(
                "SuccessRatioSampler: the storage overwrote chunks that no can_sample / sample had "
                "seen yet; a trajectory cut this way may be returned without its first chunks. "
                "Check the buffer after every extend, or give the storage more room.",
                stacklevel=2,
            )
        self._stamp[index] = torch.arange(self._write_count, self._write_count + n)
        self._version[index] = self._policy_version
        self._live[index] = True
        self._write_count += n

    def add(self, index: int) -> None:
        self.extend(torch.as_tensor([int(index)]))

    def mark_update(self, index, *, storage: Storage | None = None) -> None:
        """TorchRL's writers call this after every write with the buffer's storage: kept (weakly)
        so that ``ran_out`` (``for omega in rb``) and ``rb.empty()`` know the storage before the
        first ``can_sample`` / ``sample``."""
        if storage is not None and self._last_storage() is not storage:
            self._storage_ref = weakref.ref(storage)

    # ------------------------------------------------------------------ storage scan
    def _read(self, storage: Storage, n: int) -> dict:
        keys = [self.traj_key, self.done_key, self.success_key]
        if self.version_key is not None:
            keys.append(self.version_key)
        if self.mirrored:
            keys.append(self.pair_key)
        if isinstance(storage, TensorStorage) and getattr(storage, "_storage", None) is not None:
            data = storage._storage
            if not is_tensor_collection(data):
                raise TypeError("SuccessRatioSampler needs tensordict data in the storage.")
            sl = slice(0, n)
        else:
            data = storage.get(torch.arange(n))
            if not is_tensor_collection(data):
                raise TypeError(
                    f"SuccessRatioSampler needs tensordict data in a TensorStorage (LazyTensorStorage "
                    f"or LazyMemmapStorage), got {type(storage).__name__} holding "
                    f"{type(data).__name__}: ReplayBuffer's default storage is a ListStorage; pass "
                    "storage=LazyTensorStorage(n)."
                )
            sl = slice(None)
        out = {}
        for key in keys:
            value = data.get(key, None)
            if value is None:
                hint = ""
                if key == self.pair_key:
                    hint = (
                        " (mirrored=True: use TrajectoryPerturbation(mirrored=True) or pass "
                        "pair_key)"
                    )
                elif key == self.traj_key:
                    hint = " (TorchRL collectors write ('collector', 'traj_ids'))"
                raise KeyError(
                    f"SuccessRatioSampler: key {key!r} not found in the stored data{hint}. "
                    f"Stored keys: {sorted(map(str, data.keys(True, True)))}."
                )
            value = value[sl].reshape(n, -1).cpu()
            if key == self.traj_key and value.shape[1] != 1:
                raise ValueError(
                    f"SuccessRatioSampler: each stored element must be one chunk, but {key!r} has "
                    f"{value.shape[1]} entries per element (storage of shape {tuple(value.shape)}): "
                    "extend the buffer with data.reshape(-1)."
                )
            if key in (self.done_key, self.success_key):
                value = value.bool().any(-1)
            else:
                value = value[:, 0].long()
            out[key] = value
        return out

    def _scan(self, storage: Storage) -> dict:
        """Updates the bookkeeping from the storage and returns the eligible groups."""
        if storage.ndim != 1:
            raise ValueError(
                "SuccessRatioSampler needs a 1-D storage of chunks, got "
                f"storage.ndim={storage.ndim}: build it with ndim=1 (the default, e.g. "
                "LazyTensorStorage(n)) and extend the buffer with data.reshape(-1)."
            )
        n = len(storage)
        self._storage_ref = weakref.ref(storage)
        self._grow(n)
        wrapped_oldest = None
        if n and (self._stamp[:n] < 0).any():
            # slots written without the extend hook (e.g. a pre-filled storage): adopt them, in
            # write order, as writes of now (a negative stamp is "never written": they would be
            # adopted again, used again and never go stale, at every later scan)
            fresh = torch.nonzero(self._stamp[:n] < 0).squeeze(-1)
            if n == getattr(storage, "max_size", None):
                # a full storage may have wrapped (nothing tells, even when its last write ended on
                # the last slot): the slots after the last write are the older, and the trajectory
                # of the oldest may have lost its first chunks to the wrap, so it is dropped as
                # broken (a storage filled exactly once loses one whole trajectory to this)
                cursor = getattr(storage, "_last_cursor_index", None)
                oldest = (cursor + 1) % n if isinstance(cursor, int) else 0
                fresh = fresh[torch.argsort((fresh - oldest) % n)]
                if bool((fresh == oldest).any()):
                    wrapped_oldest = oldest
            self._stamp[fresh] = torch.arange(self._write_count, self._write_count + fresh.numel())
            self._write_count += fresh.numel()
            self._version[fresh] = self._policy_version
            self._live[fresh] = True
        self._checked_write_count = self._write_count
        live = torch.nonzero(self._live[:n]).squeeze(-1)
        status = {"successes": [], "failures": [], "incomplete": 0, "groups": []}
        if not live.numel():
            self._first_stamp.clear()
            self._seen_complete.clear()
            self._last_counts = (0, 0, 0)
            return status
        cols = self._read(storage, n)
        if wrapped_oldest is not None:
            tid = int(cols[self.traj_key][wrapped_oldest])
            if tid >= 0 and tid not in self._broken_ids:
                self._broken_ids.add(tid)
                self._num_dropped_broken += 1
        traj = cols[self.traj_key][live]
        # slots without a trajectory id (e.g. collector padding) are never used
        bad = traj < 0
        if bad.any():
            self._live[live[bad]] = False
            live, traj = live[~bad], traj[~bad]
        stamp = self._stamp[live]
        order = torch.argsort(stamp)
        order = order[torch.argsort(traj[order], stable=True)]
        live, traj, stamp = live[order], traj[order], stamp[order]
        uniq, segment, counts = torch.unique_consecutive(
            traj, return_inverse=True, return_counts=True
        )
        ends = counts.cumsum(0)
        starts = ends - counts
        early_done = cols[self.done_key][live].clone()
        early_done[ends - 1] = False
        if early_done.any():
            tid = int(traj[early_done][0])
            raise ValueError(
                f"SuccessRatioSampler: trajectory id {tid} has chunks stored after its done chunk: "
                "two episodes share an id (two collectors without a shared trajectory-id pool, or "
                "data from another run extended into this buffer?). Each episode needs its own "
                f"{self.traj_key!r}."
            )
        last_slot = live[ends - 1]
        done = cols[self.done_key][last_slot]
        success = cols[self.success_key][last_slot]
        first_stamp = stamp[starts]
        last_stamp = stamp[ends - 1]
        if self.version_key is not None:
            versions = cols[self.version_key][live]
        else:
            versions = self._version[live]
        min_version = torch.full((uniq.numel(),), torch.iinfo(torch.long).max).scatter_reduce(
            0, segment, versions, reduce="amin"
        )
        end_version = versions[ends - 1].tolist()  # the policy that ran each trajectory's last chunk
        pair = cols[self.pair_key][last_slot].tolist() if self.mirrored else None
        starts, ends = starts.tolist(), ends.tolist()
        done, success = done.tolist(), success.tolist()
        first_stamp, last_stamp = first_stamp.tolist(), last_stamp.tolist()
        min_version = min_version.tolist()
        tids = uniq.tolist()

        # in_flight_only with mirrored pairs: a pair is in flight while any member runs or ended
        # under the current policy, and its members go (or stay) together
        pairs_in_flight = (
            {
                pair[j]
                for j, tid in enumerate(tids)
                if (not done[j] or end_version[j] >= self._policy_version) and tid not in self._broken_ids
            }
            if self.mirrored and self.in_flight_only
            else set()
        )
        present = set(tids)
        if self.mirrored:
            # the members each stored pair has had: a finished member that the storage overwrote
            # whole leaves its partner alone, and a pair is never split (pairs no longer stored
            # are forgotten)
            members = {k: self._pair_members.get(k, set()) for k in set(pair)}
            _add_pair_members(members, pair, tids)
            self._pair_members = members
        for tid in list(self._first_stamp):
            if tid not in present and tid not in self._seen_complete and tid not in self._broken_ids:
                # a running trajectory whose every stored chunk was overwritten: what it goes on
                # with is not a whole trajectory either
                self._broken_ids.add(tid)
                self._num_dropped_broken += 1
        keep_first, seen, incomplete_pairs, groups = {}, set(), set(), {}
        for j, tid in enumerate(tids):
            slots = live[starts[j] : ends[j]]
            if tid in self._broken_ids:
                # more chunks of a trajectory already dropped as broken: dropped too
                self._live[slots] = False
                if self.mirrored:
                    self._broken_pairs.add(pair[j])
                if done[j]:
                    self._broken_ids.discard(tid)  # it ended: nothing more of it will come
                continue
            known = self._first_stamp.get(tid)
            if known is not None and first_stamp[j] > known:
                # its first chunks were overwritten: the rest is not a whole trajectory, and
                # neither is what it goes on with (remembered until it ends)
                self._live[slots] = False
                self._num_dropped_broken += 1
                if self.mirrored:
                    self._broken_pairs.add(pair[j])  # its partner goes too: pairs stay whole
                if not done[j]:
                    self._broken_ids.add(tid)
                continue
            keep_first[tid] = first_stamp[j] if known is None else known
            if not done[j]:
                status["incomplete"] += 1
                if self.mirrored:
                    incomplete_pairs.add(pair[j])
                continue
            if tid not in self._seen_complete:
                self._episodes_since_fill += 1
            if (
                self.max_staleness is not None
                and self._policy_version - min_version[j] > self.max_staleness
            ) or (
                self._discard_before is not None and keep_first[tid] < self._discard_before
            ) or (
                self.in_flight_only
                and end_version[j] < self._policy_version
                and not (self.mirrored and pair[j] in pairs_in_flight)
            ):
                self._live[slots] = False
                self._num_dropped_stale += 1
                del keep_first[tid]
                continue
            seen.add(tid)
            status["successes" if success[j] else "failures"].append(tid)
            traj_info = {
                "tid": tid,
                "slots": slots,
                "success": bool(success[j]),
                "last": last_stamp[j],
                "versions": (min_version[j], end_version[j]),
            }
            groups.setdefault(pair[j] if self.mirrored else tid, []).append(traj_info)
        if self.mirrored:
            for key, g in groups.items():
                if key not in incomplete_pairs and len(g) < len(self._pair_members.get(key, ())):
                    self._broken_pairs.add(key)  # a member is gone (overwritten): its partner goes too
        if self.mirrored and self._broken_pairs:
            # the finished partners of broken members: dropped (a pair is never split)
            for key in [k for k in groups if k in self._broken_pairs]:
                for t in groups.pop(key):
                    self._live[t["slots"]] = False
                    self._num_dropped_broken += 1
                    seen.discard(t["tid"])
                    keep_first.pop(t["tid"], None)
                    status["successes" if t["success"] else "failures"].remove(t["tid"])
                if key not in incomplete_pairs:
                    self._broken_pairs.discard(key)
        self._first_stamp = keep_first
        self._seen_complete = seen
        self._last_counts = (len(status["successes"]), len(status["failures"]), status["incomplete"])
        # a mirrored group is eligible once none of its members is still running
        status["groups"] = [g for key, g in groups.items() if key not in incomplete_pairs]
        return status

    def _select(self, groups: list) -> list | None:
        """Ω from the eligible groups (a trajectory, or a mirrored pair), or ``None``.

        Exact over the five kinds of group (a success, a failure; a pair of successes, of a
        success and a failure, of failures): of the counts per kind that make ``|Ω|`` trajectories
        with at most the target's failures, the one with the most failures (up to the target),
        then the freshest (its oldest group the most recent); each kind gives its most recent
        groups. Without pairs this is: the most recent failures up to the target, the rest the
        most recent successes. Cost: a few candidates per count of the failure-holding pairs.
        """
        n, n_f_max = self.num_trajectories, self.num_failures_target
        single_s, single_f, pair_ss, pair_sf, pair_ff = (1, 0), (1, 1), (2, 0), (2, 1), (2, 2)
        kinds: dict[tuple[int, int], list] = {k: [] for k in (single_s, single_f, pair_ss, pair_sf, pair_ff)}
        for g in sorted(groups, key=lambda g: max(t["last"] for t in g), reverse=True):
            kind = (len(g), sum(not t["success"] for t in g))
            if kind not in kinds:
                raise ValueError(
                    f"SuccessRatioSampler: {len(g)} finished trajectories {[t['tid'] for t in g]} share one "
                    "mirrored pair id: pair ids must be unique across everything that extends this "
                    "buffer (several perturbation transforms or collectors feeding one buffer?).")
            kinds[kind].append(g)
        avail = {k: len(v) for k, v in kinds.items()}
        recency = {k: [max(t["last"] for t in g) for g in v] for k, v in kinds.items()}  # newest first
        prefix = {k: [0, *itertools.accumulate(r)] for k, r in recency.items()}
        best, best_score = None, None
        inf = float("inf")

        def newest_of(kind, count):  # the recency of the oldest of a kind's `count` newest groups
            return recency[kind][count - 1] if count else inf

        for c_ff in range(min(avail[pair_ff], n_f_max // 2, n // 2) + 1):
            for c_sf in range(min(avail[pair_sf], n_f_max - 2 * c_ff, n // 2 - c_ff) + 1):
                base = n - 2 * (c_ff + c_sf)  # trajectories left for success pairs and singles
                pair_fails = c_sf + 2 * c_ff
                low = max(0, -(-(base - avail[single_s] - avail[single_f]) // 2))
                high = min(avail[pair_ss], base // 2)
                if low > high:
                    continue
                # singles take as many failures as the target still allows, m where rest >= m: the
                # success pairs c_ss of the window [w_lo, w_hi] give the most failures. In it, the
                # oldest success pair gets older and the oldest success single newer as c_ss grows,
                # so the freshest pick is where they cross (a bisection); below the window only
                # its first point can be best (fewer failures, more the fewer pairs)
                m = min(avail[single_f], n_f_max - pair_fails)
                w_lo = max(low, -(-(base - m - avail[single_s]) // 2))
                w_hi = min(high, (base - m) // 2)
                candidates = {low, min(high, max(low, (base - m) // 2 + 1))}
                if w_lo <= w_hi:
                    lo, hi = w_lo, w_hi  # the last c_ss whose pairs are still as new as the singles
                    while lo < hi:
                        mid = (lo + hi + 1) // 2
                        if newest_of(pair_ss, mid) >= newest_of(single_s, base - 2 * mid - m):
                            lo = mid
                        else:
                            hi = mid - 1
                    candidates |= {w_lo, w_hi, lo, min(lo + 1, w_hi)}
                for c_ss in candidates:
                    rest = base - 2 * c_ss
                    c_f = min(avail[single_f], n_f_max - pair_fails, rest)
                    if rest - c_f > avail[single_s]:
                        continue
                    take = {single_s: rest - c_f, single_f: c_f, pair_ss: c_ss, pair_sf: c_sf, pair_ff: c_ff}
                    oldest = min(newest_of(k, c) for k, c in take.items())
                    score = (pair_fails + c_f, oldest, sum(prefix[k][c] for k, c in take.items()))
                    if best_score is None or score > best_score:
                        best, best_score = take, score
        if best is None:
            return None
        trajs = [t for k, c in best.items() for g in kinds[k][:c] for t in g]
        return sorted(trajs, key=lambda t: t["last"])

    def _not_ready(self, status: dict, storage_len: int) -> OmegaNotReady:
        s, f = len(status["successes"]), len(status["failures"])
        n_f = min(self.num_failures_target, f)
        need = self.num_trajectories - n_f
        if storage_len == 0:
            msg = "SuccessRatioSampler: the replay buffer is empty; extend it with collected data."
        else:
            msg = (
                f"SuccessRatioSampler: cannot fill Ω yet: have {s} successes and {f} failures "
                f"(complete, fresh, unconsumed) and {status['incomplete']} unfinished "
                f"trajectories; need {need} successes with {n_f} failures for "
                f"|Ω|={self.num_trajectories} (target {self.num_successes_target}:"
                f"{self.num_failures_target}, |S| > 2|F|)"
                + (", whole mirrored pairs only" if self.mirrored else "")
                + ". Keep collecting."
            )
        return OmegaNotReady(
            msg,
            num_successes=s,
            num_failures=f,
            num_incomplete=status["incomplete"],
            needed_successes=need,
        )

    def _check_timeout(self, status: dict) -> None:
        limit = self.max_episodes_without_fill
        if limit is not None and self._episodes_since_fill > limit:
            need = self.num_trajectories - min(self.num_failures_target, len(status["failures"]))
            raise OmegaFillTimeout(
                f"SuccessRatioSampler: {self._episodes_since_fill} episodes completed since Ω was "
                f"last filled (limit max_episodes_without_fill={limit}) and it still can't be: "
                f"{len(status['successes'])} successes / {len(status['failures'])} failures "
                f"available, {need} successes needed. Successes are not coming: check the "
                "task / policy (success rate ~0?) and sigma, lower success_fraction / "
                "num_trajectories, or raise the limit."
            )

    # ------------------------------------------------------------------ Sampler API
    def _check_batch_size(self, batch_size) -> None:
        if batch_size is not None and int(batch_size) != self.num_trajectories:
            raise ValueError(
                f"SuccessRatioSampler samples whole trajectories: batch_size counts trajectories "
                f"and must equal num_trajectories={self.num_trajectories}, got {batch_size}. "
                f"Build the buffer with batch_size={self.num_trajectories} or call "
                f"rb.sample({self.num_trajectories})."
            )

    def _cannot_fill_yet(self, storage: Storage) -> bool:
        """A vectorized check that spares ``can_sample`` the full scan while Ω clearly can't fill.

        The live, finished successes are an upper bound on the available ones (a full scan can
        only drop some as stale or broken): while it is short of the successes Ω needs, the full
        scan would answer ``False`` too. The check keeps the bookkeeping a scan at this call
        would keep (the first stamp of each new trajectory, for the broken-start test; the
        episodes finished since the last fill, for the timeout), so answers, Ω's and timeouts
        are those of a scan at every call. Deferred are only the stale drops (``omega_status``'s
        drop counters can then split or count differently when the storage overwrites a stale
        trajectory before the next scan).
        """
        n = len(storage)
        self._storage_ref = weakref.ref(storage)
        if n == 0 or n > self._stamp.numel():
            return False
        stamp = self._stamp[:n]
        if (stamp < 0).any():  # slots written without the extend hook: the scan adopts them
            return False
        cols = self._read(storage, n)
        traj = cols[self.traj_key]
        live = self._live[:n] & (traj >= 0)
        finished = cols[self.done_key] & live
        successes = finished & cols[self.success_key]
        num_s = int(successes.sum())
        if num_s >= self.num_trajectories - self.num_failures_target:
            return False
        idx = torch.nonzero(live).squeeze(-1)
        uniq, inverse = torch.unique(traj[idx], return_inverse=True)
        first = torch.full((uniq.numel(),), torch.iinfo(torch.long).max).scatter_reduce(
            0, inverse, stamp[idx], reduce="amin"
        )
        first_of = dict(zip(uniq.tolist(), first.tolist()))
        if self.mirrored:  # as the scan does: which trajectories each stored pair has had
            pair_of = cols[self.pair_key][idx]
            span = int(uniq.max()) + 1 if uniq.numel() else 1
            combos = torch.unique(pair_of * span + traj[idx])  # 1-D: far cheaper than unique(dim=1)
            _add_pair_members(self._pair_members, (combos // span).tolist(), (combos % span).tolist())
        for tid, f in first_of.items():
            if tid not in self._broken_ids:
                self._first_stamp.setdefault(tid, f)
        for tid in traj[finished & (stamp >= self._checked_write_count)].tolist():
            # finished since the last check: counted as the scan counts it (once, not broken)
            if (
                tid not in self._seen_complete
                and tid not in self._broken_ids
                and first_of[tid] <= self._first_stamp[tid]
            ):
                self._episodes_since_fill += 1
                self._seen_complete.add(tid)
        self._checked_write_count = self._write_count
        limit = self.max_episodes_without_fill
        if limit is not None and self._episodes_since_fill > limit:
            return False  # the scan raises the timeout with its counts
        num_f = int(finished.sum()) - num_s
        self._last_counts = (num_s, num_f, uniq.numel() - num_s - num_f)
        return True

    def can_sample(self, storage: Storage, batch_size: int | None = None) -> bool:
        """Whether Ω can be filled now (raises :class:`OmegaFillTimeout` past the limit)."""
        self._check_batch_size(batch_size)
        if len(storage) == 0:
            return False
        if self._cannot_fill_yet(storage):
            return False
        status = self._scan(storage)
        if self._select(status["groups"]) is not None:
            return True
        self._check_timeout(status)
        return False

    def omega_status(self, storage: Storage) -> dict:
        """Counts for logging: available successes / failures, unfinished, drops, episodes."""
        if len(storage):
            status = self._scan(storage)
        else:
            status = {"successes": [], "failures": [], "incomplete": 0}
        return {
            "num_successes": len(status["successes"]),
            "num_failures": len(status["failures"]),
            "num_incomplete": status["incomplete"],
            "num_consumed": self._num_consumed,
            "num_dropped_stale": self._num_dropped_stale,
            "num_dropped_broken": self._num_dropped_broken,
            "episodes_since_fill": self._episodes_since_fill,
            "policy_version": self._policy_version,
        }

    @property
    def last_status(self) -> dict:
        """Ω's fill as of the last scan (``can_sample`` / ``sample`` / ``omega_status``), no rescan.

        ``num_successes`` / ``num_failures``: complete, fresh, unconsumed trajectories available
        then; ``needed_successes`` / ``needed_failures``: what the next Ω takes from them (the
        failures up to the target, the rest successes), so a loop can show its progress cheaply.
        While ``can_sample`` answers from its quick check (Ω clearly short of successes) the
        counts are that check's: finished, unconsumed trajectories, of which the next full scan
        may still drop a few as stale.
        """
        s, f, incomplete = self._last_counts
        n_f = min(self.num_failures_target, f)
        return {
            "num_successes": s,
            "num_failures": f,
            "num_incomplete": incomplete,
            "needed_successes": self.num_trajectories - n_f,
            "needed_failures": n_f,
        }

    def sample(self, storage: Storage, batch_size: int | None = None) -> tuple[torch.Tensor, dict]:
        """Returns the storage indices of every chunk of Ω's trajectories and ``info``.

        Raises:
            OmegaNotReady: Ω can't be filled yet (or the buffer is empty).
            OmegaFillTimeout: ``max_episodes_without_fill`` exceeded.
        """
        self._check_batch_size(batch_size)
        self._pending = None
        if len(storage) == 0:
            raise self._not_ready({"successes": [], "failures": [], "incomplete": 0}, 0)
        status = self._scan(storage)
        selected = self._select(status["groups"])
        if selected is None:
            self._check_timeout(status)
            raise self._not_ready(status, len(storage))
        index = torch.cat([t["slots"] for t in selected])
        if self.feedback == "failure_aware":
            values = [1.0 if t["success"] else -1.0 for t in selected]
        else:
            values = [1.0 if t["success"] else 0.0 for t in selected]
        lengths = torch.as_tensor([t["slots"].numel() for t in selected])
        feedback = torch.as_tensor(values, dtype=torch.float32).repeat_interleave(lengths)
        # consume
        self._live[index] = False
        for t in selected:
            self._first_stamp.pop(t["tid"], None)
            self._seen_complete.discard(t["tid"])
        self._num_consumed += len(selected)
        n_s_used = sum(t["success"] for t in selected)
        n_f_used = len(selected) - n_s_used
        version = self._policy_version
        self._last_omega = {
            "policy_version": version,
            "num_trajectories": len(selected),
            "num_successes": n_s_used,
            "num_failures": n_f_used,
            "num_in_flight": sum(t["versions"][0] < version <= t["versions"][1] for t in selected),
            "num_left_over": sum(t["versions"][1] < version for t in selected),
            "oldest_version": min(t["versions"][0] for t in selected),
            "num_dropped_stale": self._num_dropped_stale,
        }
        s_left, f_left, incomplete = self._last_counts
        self._last_counts = (s_left - n_s_used, f_left - n_f_used, incomplete)
        self._episodes_since_fill = 0
        device = getattr(storage, "device", None)
        if isinstance(device, torch.device) or (isinstance(device, str) and device != "auto"):
            index = index.to(device)
            feedback = feedback.to(device)
        self._pending = (index.numel(), feedback)
        return index, {self.feedback_key: feedback}

    def _set_sample_names(self, data):
        pending, self._pending = self._pending, None
        if pending is None or not is_tensor_collection(data):
            return data
        n, feedback = pending
        if data.batch_size[:1] != torch.Size([n]):
            return data
        feedback = feedback.to(data.device) if data.device is not None else feedback
        if data.is_locked:
            with data.unlock_():
                data.set(self.feedback_key, feedback)
        else:
            data.set(self.feedback_key, feedback)
        return data

    @property
    def last_omega(self) -> dict | None:
        """What the last Ω held (``None`` before the first :meth:`sample`), for logging staleness.

        ``num_trajectories`` / ``num_successes`` / ``num_failures``; ``num_in_flight``: its
        trajectories that started under an older policy and finished under the current one;
        ``num_left_over``: those that had finished under an older policy (``in_flight_only``
        keeps these at 0 but for the early member of a mirrored pair in flight,
        ``max_staleness=0`` both); ``oldest_version``: its oldest chunk's
        policy version; ``policy_version``: the version it was sampled at; ``num_dropped_stale``:
        the trajectories dropped as stale so far (as :meth:`omega_status` counts them).
        """
        return None if self._last_omega is None else dict(self._last_omega)

    @property
    def ran_out(self) -> bool:
        """Whether Ω cannot be filled now from the storage the sampler last read (TorchRL's
        iteration protocol): ``for omega in rb`` yields Ω's while they can be filled, then stops.
        The storage is known from the buffer's first write on (:meth:`mark_update`): an emptied
        buffer then yields nothing. ``False`` before any write (a buffer never written to: its
        first ``sample`` says it is empty)."""
        storage = self._last_storage()
        if storage is None:
            return False
        return not self.can_sample(storage)

    @ran_out.setter
    def ran_out(self, value) -> None:
        return

    def _last_storage(self) -> Storage | None:
        """The storage last written or read (held weakly; ``None`` before any write or scan, or once
        it is gone)."""
        ref = getattr(self, "_storage_ref", None)
        return None if ref is None else ref()

    def _running_at_empty(self) -> set[int]:
        """The trajectories still running when the buffer is emptied (``ReplayBuffer.empty`` calls
        the sampler's ``_empty`` before the storage's, so the storage still holds them): what they
        go on with after the empty lacks their first chunks, so it is dropped as broken, until
        their done chunk. A collector started afresh after the empty must not reuse those ids
        (TorchRL's ``Collector`` numbers its trajectories from 0): its episode under such an id
        would be dropped too."""
        running = set(getattr(self, "_broken_ids", set()))
        storage = self._last_storage()
        n = 0 if storage is None else len(storage)
        if n == 0:
            if storage is None and getattr(self, "_write_count", 0) > 0:
                warnings.warn(
                    "SuccessRatioSampler: the buffer was emptied before any can_sample / sample saw "
                    "its storage, so the trajectories running then are not known; what they go on "
                    "with may be returned without its first chunks. Call rb.can_sample() before "
                    "rb.empty(), or empty only between episodes.",
                    stacklevel=3,
                )
            return running
        self._grow(n)
        cols = self._read(storage, n)
        traj = cols[self.traj_key]
        live = (self._live[:n] | (self._stamp[:n] < 0)) & (traj >= 0)
        ids = set(traj[live].tolist())
        finished = set(traj[live & cols[self.done_key]].tolist())
        return running | (ids - finished)

    def _empty(self) -> None:
        carried = self._running_at_empty() if hasattr(self, "_stamp") else set()
        self._stamp = torch.zeros(0, dtype=torch.long)
        self._version = torch.zeros(0, dtype=torch.long)
        self._live = torch.zeros(0, dtype=torch.bool)
        self._write_count = 0
        self._first_stamp: dict[int, int] = {}
        self._seen_complete: set[int] = set()
        self._broken_ids: set[int] = set()  # dropped as broken and still running
        self._broken_pairs: set[int] = set()  # mirrored pairs with a broken member (partner waits)
        self._pair_members: dict[int, set[int]] = {}  # mirrored: the trajectories seen under each stored pair id
        self._discard_before: int | None = None  # discard_stored with version_key: write count
        self._warned_unscanned = False
        self._episodes_since_fill = 0
        self._num_consumed = 0
        self._last_omega = None
        self._num_dropped_stale = 0
        self._num_dropped_broken = 0
        self._pending = None
        self._last_counts = (0, 0, 0)
        self._checked_write_count = 0
        self._broken_ids |= carried  # running at the empty: the rest of them is not whole
        self._num_dropped_broken = len(carried)

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()  # TorchRL's: the generator (_rng) is not pickled
        state.pop("_storage_ref", None)  # a weak reference (not picklable); the next scan sets it
        return state

    def state_dict(self) -> dict[str, Any]:
        first_ids = sorted(self._first_stamp)
        return OrderedDict(
            num_trajectories=self.num_trajectories,
            success_fraction=self.success_fraction,
            feedback=self.feedback,
            max_staleness=-1 if self.max_staleness is None else self.max_staleness,
            in_flight_only=self.in_flight_only,
            mirrored=self.mirrored,
            policy_version=self._policy_version,
            write_count=self._write_count,
            checked_write_count=self._checked_write_count,
            episodes_since_fill=self._episodes_since_fill,
            num_consumed=self._num_consumed,
            num_dropped_stale=self._num_dropped_stale,
            num_dropped_broken=self._num_dropped_broken,
            stamp=self._stamp.clone(),
            version=self._version.clone(),
            live=self._live.clone(),
            first_stamp_ids=torch.as_tensor(first_ids, dtype=torch.long),
            first_stamp_values=torch.as_tensor(
                [self._first_stamp[i] for i in first_ids], dtype=torch.long
            ),
            seen_complete=torch.as_tensor(sorted(self._seen_complete), dtype=torch.long),
            broken_ids=torch.as_tensor(sorted(self._broken_ids), dtype=torch.long),
            broken_pairs=torch.as_tensor(sorted(self._broken_pairs), dtype=torch.long),
            pair_member_pairs=torch.as_tensor(
                [k for k in sorted(self._pair_members) for _ in sorted(self._pair_members[k])], dtype=torch.long
            ),
            pair_member_ids=torch.as_tensor(
                [t for k in sorted(self._pair_members) for t in sorted(self._pair_members[k])], dtype=torch.long
            ),
            # discard_stored with version_key: the write count before which trajectories are dropped
            **({} if self._discard_before is None else {"discard_before": self._discard_before}),
        )

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restores a :meth:`state_dict` (refused when the Ω settings differ).

        The stored trajectories come back as they were saved, the unfinished ones included: a
        collector that goes on must not reuse their ids. TorchRL's ``Collector`` numbers its
        trajectories from 0 again unless its own state is loaded too, and a new episode would then
        join an unfinished stored one. When the collector starts afresh, call
        :meth:`discard_stored` after loading (or load the collector's state with the buffer's).
        """
        mine = {"max_staleness": -1 if self.max_staleness is None else self.max_staleness}
        for name in ("num_trajectories", "success_fraction", "feedback", "max_staleness", "in_flight_only", "mirrored"):
            if name in state_dict and _plain(state_dict[name]) != mine.get(name, getattr(self, name)):
                saved = _plain(state_dict[name])
                if name == "max_staleness" and saved == -1:
                    saved = None  # how state_dict writes "no bound"
                raise ValueError(
                    f"SuccessRatioSampler.load_state_dict: {name}={saved!r} in "
                    f"the state dict, {getattr(self, name)!r} in this sampler."
                )
        self._policy_version = int(state_dict["policy_version"])
        self._write_count = int(state_dict["write_count"])
        self._episodes_since_fill = int(state_dict["episodes_since_fill"])
        self._num_consumed = int(state_dict["num_consumed"])
        self._num_dropped_stale = int(state_dict["num_dropped_stale"])
        self._num_dropped_broken = int(state_dict["num_dropped_broken"])
        self._stamp = torch.as_tensor(state_dict["stamp"]).clone().long()
        self._version = torch.as_tensor(state_dict["version"]).clone().long()
        self._live = torch.as_tensor(state_dict["live"]).clone().bool()
        ids = torch.as_tensor(state_dict["first_stamp_ids"]).tolist()
        vals = torch.as_tensor(state_dict["first_stamp_values"]).tolist()
        self._first_stamp = dict(zip(ids, vals))
        self._seen_complete = set(torch.as_tensor(state_dict["seen_complete"]).tolist())
        broken = state_dict.get("broken_ids")  # absent in state dicts saved before it existed
        self._broken_ids = set() if broken is None else set(torch.as_tensor(broken).tolist())
        pairs = state_dict.get("broken_pairs")
        self._broken_pairs = set() if pairs is None else set(torch.as_tensor(pairs).tolist())
        self._pair_members = {}
        if state_dict.get("pair_member_pairs") is not None:  # absent in older state dicts
            for k, t in zip(torch.as_tensor(state_dict["pair_member_pairs"]).tolist(),
                            torch.as_tensor(state_dict["pair_member_ids"]).tolist()):
                self._pair_members.setdefault(k, set()).add(t)
        before = state_dict.get("discard_before")
        self._discard_before = None if before is None else int(_plain(before))
        self._last_omega, self._last_counts = None, (0, 0, 0)  # logging: as of the next scan
        self._pending = None
        # the writes every scan had seen at the save (older states: all of them; their finished
        # trajectories already counted are in seen_complete)
        self._checked_write_count = int(_plain(state_dict.get("checked_write_count", self._write_count)))

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(dict(self.state_dict()), path / "success_ratio_sampler.pt")

    def loads(self, path) -> None:
        self.load_state_dict(torch.load(Path(path) / "success_ratio_sampler.pt"))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_trajectories={self.num_trajectories}, "
            f"target={self.num_successes_target}:{self.num_failures_target}, "
            f"feedback={self.feedback!r}, max_staleness={self.max_staleness}, "
            f"in_flight_only={self.in_flight_only}, "
            f"mirrored={self.mirrored}, policy_version={self._policy_version})"
        )


def _plain(value):
    if isinstance(value, torch.Tensor):
        return value.item()
    return value
