"""SuccessRatioSampler: Ω of whole, complete, fresh trajectories with |S| > 2|F|."""
from __future__ import annotations

import random
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer

from torchrl_oes.data import OmegaFillTimeout, OmegaNotReady, SuccessRatioSampler


def chunks(trajs, pair=None, version=None):
    """trajs: list of (traj_id, num_chunks, outcome) with outcome True/False/None (unfinished).

    Each chunk carries ("step") = its index within the trajectory, to check ordering.
    """
    ids, done, success, step, pairs, versions = [], [], [], [], [], []
    for j, (tid, length, outcome) in enumerate(trajs):
        for k in range(length):
            last = k == length - 1 and outcome is not None
            ids.append(tid)
            step.append(k)
            done.append(last)
            success.append(bool(last and outcome))
            if pair is not None:
                pairs.append(pair[j])
            if version is not None:
                versions.append(version[j])
    n = len(ids)
    td = TensorDict(
        {
            "collector": {"traj_ids": torch.tensor(ids, dtype=torch.long)},
            "step": torch.tensor(step),
            "next": {
                "done": torch.tensor(done)[:, None],
                "success": torch.tensor(success)[:, None],
            },
        },
        batch_size=[n],
    )
    if pair is not None:
        td["mirror_pair_id"] = torch.tensor(pairs)[:, None]
    if version is not None:
        td["policy_version"] = torch.tensor(versions)
    return td


def step_rows(rows):
    """Collector rows, one per env step: (traj_id, step, done, success, mirrored pair id)."""
    return TensorDict({"collector": {"traj_ids": torch.tensor([x[0] for x in rows])},
                       "step": torch.tensor([x[1] for x in rows]),
                       "mirror_pair_id": torch.tensor([x[4] for x in rows])[:, None],
                       "next": {"done": torch.tensor([x[2] for x in rows])[:, None],
                                "success": torch.tensor([x[3] for x in rows])[:, None]}}, [len(rows)])


def make_rb(sampler, size=1000, cls=ReplayBuffer):
    return cls(storage=LazyTensorStorage(size), sampler=sampler, batch_size=sampler.num_trajectories)


def traj_summary(omega):
    """{traj_id: (steps in order, feedback values)} of a sampled batch; checks contiguity."""
    ids = omega["collector", "traj_ids"].tolist()
    out = {}
    for i, tid in enumerate(ids):
        if tid in out:
            assert ids[i - 1] == tid, "chunks of a trajectory must be contiguous"
        out.setdefault(tid, ([], []))
        out[tid][0].append(int(omega["step"][i]))
        out[tid][1].append(float(omega["feedback"][i]))
    return out


def test_basic_selection_and_feedback():
    sampler = SuccessRatioSampler(num_trajectories=5, success_fraction=0.8)  # 4:1
    rb = make_rb(sampler)
    # 6 successes (0, 2, 3, 5, 6, 7), 2 failures (1, 4), most recent last
    outcomes = {0: True, 1: False, 2: True, 3: True, 4: False, 5: True, 6: True, 7: True}
    rb.extend(chunks([(t, 3, o) for t, o in outcomes.items()]))
    assert rb.can_sample()
    omega = rb.sample()
    summary = traj_summary(omega)
    assert sorted(summary) == [3, 4, 5, 6, 7]  # most recent failure (4), 4 most recent successes
    for tid, (steps, fb) in summary.items():
        assert steps == [0, 1, 2]
        assert fb == [1.0 if outcomes[tid] else -1.0] * 3
    assert omega["next", "done"].squeeze(-1).tolist() == [False, False, True] * 5


def test_ratio_constraint_holds_over_random_fills():
    rng = random.Random(0)
    for trial in range(150):
        n = rng.choice([1, 2, 4, 5, 10])
        frac = rng.choice([0.8, 0.9, 1.0])
        sampler = SuccessRatioSampler(
            num_trajectories=n, success_fraction=frac, max_staleness=None,
            max_episodes_without_fill=None,
        )
        rb = make_rb(sampler, size=2000)
        target = sampler.num_failures_target
        # n · success_fraction successes, rounded half up; the rest may be failures, |S| > 2|F|
        assert n - target == int(n * frac + 0.5) and n - target > 2 * target
        # the finished, not yet sampled trajectories, counted here from what was written
        free_s, free_f = set(), set()
        next_id = 0
        for _ in range(rng.randint(1, 4)):
            trajs = []
            for _ in range(rng.randint(0, 12)):
                outcome = rng.choice([True, False, False, None])
                trajs.append((next_id, rng.randint(1, 4), outcome))
                {True: free_s, False: free_f}.get(outcome, set()).add(next_id)
                next_id += 1
            if trajs:
                rb.extend(chunks(trajs))
            while True:
                # Ω fills when the failures it may hold and the successes make n
                expected = len(free_s) >= n - min(target, len(free_f))
                assert rb.can_sample() == expected
                if not expected:
                    break
                summary = traj_summary(rb.sample())
                picked_s = {t for t, v in summary.items() if v[1][0] == 1.0}
                picked_f = {t for t, v in summary.items() if v[1][0] == -1.0}
                assert picked_s <= free_s and picked_f <= free_f  # finished, and not sampled before
                assert len(picked_s) + len(picked_f) == n == len(summary)
                assert len(picked_s) > 2 * len(picked_f)
                assert len(picked_f) <= target
                assert all(v[0] == list(range(len(v[0]))) for v in summary.values())
                free_s -= picked_s
                free_f -= picked_f
        with pytest.raises(OmegaNotReady):
            rb.sample()


def test_quick_check_answers_as_the_full_scan_would():
    # can_sample skips its full scan while Omega clearly can't fill: over random collector-like
    # streams (trajectories continuing across batches, a small circular storage that overwrites,
    # staleness, the fill timeout) every answer, every Omega and every timeout must be the same
    # as a sampler that always scans, with far fewer scans
    rng = random.Random(1)
    scans = {"quick": 0, "full": 0}
    for trial in range(60):
        n = rng.choice([2, 5, 10])
        kwargs = dict(num_trajectories=n, success_fraction=rng.choice([0.8, 1.0]),
                      max_staleness=rng.choice([0, 1, None]), in_flight_only=rng.choice([False, True]),
                      max_episodes_without_fill=rng.choice([None, 40]))
        size = rng.choice([40, 90, 400])
        quick, full = SuccessRatioSampler(**kwargs), SuccessRatioSampler(**kwargs)
        full._cannot_fill_yet = lambda storage: False
        for name, sampler in (("quick", quick), ("full", full)):
            scan = sampler._scan

            def counted(storage, _scan=scan, _name=name):
                scans[_name] += 1
                return _scan(storage)

            sampler._scan = counted
        rb_q, rb_f = make_rb(quick, size=size), make_rb(full, size=size)
        rows = [None] * 4  # the trajectory each env row is running
        next_id, p_success = 0, rng.choice([0.1, 0.3, 0.6])
        for _ in range(60):
            trajs = []
            for r in range(len(rows)):
                if rows[r] is None:
                    rows[r], next_id = next_id, next_id + 1
                length = rng.randint(1, 3)
                outcome = None
                if rng.random() < 0.4:
                    outcome = rng.random() < p_success
                trajs.append((rows[r], length, outcome))
                if outcome is not None:
                    rows[r] = None
            batch = chunks(trajs)
            rb_q.extend(batch.clone())
            rb_f.extend(batch.clone())
            answers = []
            for rb in (rb_q, rb_f):
                try:
                    answers.append(rb.can_sample())
                except OmegaFillTimeout:
                    answers.append("timeout")
            assert answers[0] == answers[1]
            if answers[0] == "timeout":
                break
            if answers[0]:
                a, b = rb_q.sample(), rb_f.sample()
                assert a["collector", "traj_ids"].tolist() == b["collector", "traj_ids"].tolist()
                assert a["feedback"].tolist() == b["feedback"].tolist()
                quick.update_policy_version()
                full.update_policy_version()
        a, b = quick.omega_status(rb_q.storage), full.omega_status(rb_f.storage)
        # only the stale drops are deferred: their counters may differ once the storage
        # overwrites a stale trajectory before the next scan (it is dropped either way)
        for k in ("num_dropped_stale", "num_dropped_broken"):
            a.pop(k), b.pop(k)
        assert a == b
    assert scans["quick"] < 0.5 * scans["full"]


def test_successes_stand_in_for_missing_failures():
    sampler = SuccessRatioSampler(num_trajectories=10, success_fraction=0.8)
    rb = make_rb(sampler)
    rb.extend(chunks([(t, 2, True) for t in range(9)] + [(9, 2, False)]))
    omega = rb.sample()
    fb = [v[1][0] for v in traj_summary(omega).values()]
    assert fb.count(1.0) == 9 and fb.count(-1.0) == 1


def test_not_ready_reports_counts():
    sampler = SuccessRatioSampler(num_trajectories=10, success_fraction=0.8)
    rb = make_rb(sampler)
    rb.extend(chunks([(t, 2, True) for t in range(5)] + [(5, 2, False), (6, 2, None)]))
    assert not rb.can_sample()
    with pytest.raises(OmegaNotReady, match="have 5 successes and 1 failures") as err:
        rb.sample()
    assert err.value.num_successes == 5
    assert err.value.num_failures == 1
    assert err.value.num_incomplete == 1
    assert err.value.needed_successes == 9


def test_partial_trajectories_across_two_extends():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    rb = make_rb(sampler)
    first = chunks([(0, 2, None), (1, 3, True), (2, 1, None)])
    rb.extend(first)
    assert not rb.can_sample()  # only trajectory 1 is complete
    second = chunks([(0, 2, True), (2, 2, None)])
    second["step"] += 2  # continuation of trajectory 0 (steps 2, 3; it ends here)
    rb.extend(second)
    omega = rb.sample()
    summary = traj_summary(omega)
    assert sorted(summary) == [0, 1]
    assert summary[0][0] == [0, 1, 2, 3]  # both halves, in time order
    assert summary[1][0] == [0, 1, 2]
    assert sampler.omega_status(rb.storage)["num_incomplete"] == 1  # traj 2 never sampled


def test_consumption():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    rb = make_rb(sampler)
    rb.extend(chunks([(t, 2, True) for t in range(5)]))
    a = set(traj_summary(rb.sample()))
    b = set(traj_summary(rb.sample()))
    assert not a & b and len(a | b) == 4
    with pytest.raises(OmegaNotReady):
        rb.sample()
    assert sampler.omega_status(rb.storage)["num_consumed"] == 4


def test_last_status_tracks_the_fill_without_a_rescan():
    sampler = SuccessRatioSampler(num_trajectories=5, success_fraction=0.8)  # 4:1
    rb = make_rb(sampler)
    assert sampler.last_status["num_successes"] == 0
    rb.extend(chunks([(0, 2, True), (1, 1, False), (2, 2, False), (3, 3, None)]))
    assert not rb.can_sample()
    assert sampler.last_status == {"num_successes": 1, "num_failures": 2, "num_incomplete": 1,
                                   "needed_successes": 4, "needed_failures": 1}
    rb.extend(chunks([(4, 1, True), (5, 2, True), (6, 1, True), (7, 2, True)]))
    assert rb.can_sample()
    assert sampler.last_status["num_successes"] == 5
    rb.sample()  # consumes 4 successes and 1 failure: the counts follow without a rescan
    after = sampler.last_status
    assert (after["num_successes"], after["num_failures"]) == (1, 1)
    rescan = sampler.omega_status(rb.storage)
    assert (rescan["num_successes"], rescan["num_failures"], rescan["num_incomplete"]) == (1, 1, 1)


def test_staleness_drop_with_stamped_versions():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0, max_staleness=1)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 2, True), (1, 2, True), (2, 1, None)]))  # version 0
    sampler.update_policy_version()  # 1: still fresh enough
    rb.extend(chunks([(2, 1, True)]))  # traj 2 spans versions 0 and 1
    status = sampler.omega_status(rb.storage)
    assert status["num_successes"] == 3 and status["num_dropped_stale"] == 0
    sampler.update_policy_version()  # 2: everything with a version-0 chunk is stale
    rb.extend(chunks([(3, 2, True)]))
    status = sampler.omega_status(rb.storage)
    assert status["num_dropped_stale"] == 3 and status["num_successes"] == 1
    with pytest.raises(OmegaNotReady):
        rb.sample()
    rb.extend(chunks([(4, 2, True)]))
    assert sorted(traj_summary(rb.sample())) == [3, 4]


@pytest.mark.parametrize("version_key", [None, "policy_version"])
def test_in_flight_only_keeps_running_episodes_and_drops_left_overs(version_key):
    # version 0 leaves two finished trajectories (0 succeeds, 1 fails) that no Omega took, and
    # trajectory 2 running; after the update 2 finishes and 3 runs wholly under version 1
    def collect(sampler):
        rb = make_rb(sampler)
        rb.extend(chunks([(0, 2, True), (1, 2, False), (2, 1, None)], version=[0, 0, 0]))
        sampler.update_policy_version(1)
        rb.extend(chunks([(2, 1, True), (3, 2, True), (4, 2, False)], version=[1, 1, 1]))
        return rb

    def available(sampler, rb):
        status = sampler.omega_status(rb.storage)
        return status["num_successes"], status["num_failures"], status["num_dropped_stale"]

    kw = dict(num_trajectories=2, success_fraction=1.0, version_key=version_key)
    default = SuccessRatioSampler(max_staleness=1, **kw)
    assert available(default, collect(default)) == (3, 2, 0)  # the left-overs 0 and 1 are kept
    strict = SuccessRatioSampler(max_staleness=0, **kw)
    assert available(strict, collect(strict)) == (1, 1, 3)  # 2 is dropped with them
    in_flight = SuccessRatioSampler(max_staleness=1, in_flight_only=True, **kw)
    rb = collect(in_flight)
    assert available(in_flight, rb) == (2, 1, 2)  # 2 kept, 0 and 1 dropped
    assert in_flight.last_omega is None
    assert sorted(traj_summary(rb.sample())) == [2, 3]
    assert in_flight.last_omega == {
        "policy_version": 1, "num_trajectories": 2, "num_successes": 2, "num_failures": 0,
        "num_in_flight": 1, "num_left_over": 0, "oldest_version": 0, "num_dropped_stale": 2,
    }
    # the default takes a left-over when the current policy's episodes are short (most recent first)
    wide = SuccessRatioSampler(max_staleness=1, **{**kw, "num_trajectories": 3})
    rb = collect(wide)
    assert sorted(traj_summary(rb.sample())) == [0, 2, 3]
    made_of = wide.last_omega
    assert (made_of["num_in_flight"], made_of["num_left_over"], made_of["oldest_version"]) == (1, 1, 0)
    made_of["num_left_over"] = 9  # a copy: the record is the sampler's
    assert wide.last_omega["num_left_over"] == 1
    # max_staleness still bounds how old the in-flight part may be
    old = SuccessRatioSampler(max_staleness=1, in_flight_only=True, **kw)
    rb = make_rb(old)
    rb.extend(chunks([(5, 1, None)], version=[0]))
    old.update_policy_version(2)
    rb.extend(chunks([(5, 1, True), (6, 1, True)], version=[2, 2]))
    assert available(old, rb) == (1, 0, 1)
    assert "in_flight_only=True" in repr(in_flight)
    assert in_flight.state_dict()["in_flight_only"] is True


def test_discard_stored_drops_everything_stored_so_far():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0, max_staleness=1)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 2, True), (1, 2, True), (2, 1, None)]))
    assert rb.can_sample()
    assert sampler.discard_stored() == 2  # past max_staleness = 1
    assert not rb.can_sample()  # the complete ones are gone
    rb.extend(chunks([(2, 1, True), (3, 2, True)]))  # 2 started before the call: dropped too
    assert not rb.can_sample()
    rb.extend(chunks([(4, 1, True)]))
    assert sorted(traj_summary(rb.sample())) == [3, 4]
    status = sampler.omega_status(rb.storage)
    assert status["num_dropped_stale"] == 3
    with pytest.raises(ValueError, match="needs a bounded max_staleness"):
        SuccessRatioSampler(num_trajectories=2, success_fraction=1.0, max_staleness=None).discard_stored()


def test_staleness_strict_and_from_version_key():
    sampler = SuccessRatioSampler(
        num_trajectories=1, success_fraction=1.0, max_staleness=0, version_key="policy_version"
    )
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 2, True), (1, 2, True)], version=[0, 1]))
    sampler.update_policy_version(1)  # e.g. collector.policy_version
    assert sorted(traj_summary(rb.sample())) == [1]
    assert sampler.omega_status(rb.storage)["num_dropped_stale"] == 1


def test_mirrored_pairs_stay_together():
    sampler = SuccessRatioSampler(num_trajectories=4, success_fraction=0.75, mirrored=True)  # 3:1
    rb = make_rb(sampler)
    trajs = [(0, 2, True), (1, 2, False), (2, 2, True), (3, 2, True), (4, 3, True), (5, 2, None)]
    pair = [10, 10, 11, 11, 12, 12]  # (4, 5) is a pair whose partner is still running
    rb.extend(chunks(trajs, pair=pair))
    omega = rb.sample()
    assert sorted(traj_summary(omega)) == [0, 1, 2, 3]
    # traj 4 alone is complete but waits for its partner
    rb.extend(chunks([(6, 1, True), (7, 1, True)], pair=[13, 13]))
    assert not rb.can_sample()
    rb.extend(chunks([(5, 1, False)], pair=[12]))
    omega = rb.sample()
    summary = traj_summary(omega)
    assert sorted(summary) == [4, 5, 6, 7]
    pair_ids = omega["mirror_pair_id"].squeeze(-1)
    for p in pair_ids.unique():
        assert len(omega["collector", "traj_ids"][pair_ids == p].unique()) == 2


@pytest.mark.parametrize("version_key", [None, "policy_version"])
def test_in_flight_only_keeps_a_mirrored_pair_together_across_an_update(version_key):
    # pair 20 (trajectories 0, 1) is in flight at the update: 0 finished before it, 1 after;
    # pair 21 (2, 3) finished wholly before it: a left-over pair, dropped whole
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0, mirrored=True,
                                  in_flight_only=True, version_key=version_key)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 2, True), (1, 1, None), (2, 1, True), (3, 1, True)], pair=[20, 20, 21, 21],
                     version=[0, 0, 0, 0]))
    sampler.update_policy_version(1)
    assert not rb.can_sample()  # 1 still runs; 2 and 3 are left-overs
    assert sampler.omega_status(rb.storage)["num_dropped_stale"] == 2
    rb.extend(chunks([(1, 1, True)], pair=[20], version=[1]))
    omega = rb.sample()
    assert sorted(traj_summary(omega)) == [0, 1]  # the whole pair, 0 with its partner
    assert sampler.last_omega["num_in_flight"] == 1 and sampler.last_omega["num_left_over"] == 1


@pytest.mark.parametrize("quick_check_first", [False, True])
def test_a_pair_whose_finished_member_is_overwritten_is_not_returned_split(quick_check_first):
    """Pair 0 = trajectories 0 (ε) and 1 (−ε). Trajectory 0 finishes first, then the storage
    overwrites it whole while 1 still runs: 1 alone must not fill Ω as if it were a single."""
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0, mirrored=True)
    rb = ReplayBuffer(storage=LazyTensorStorage(5), sampler=sampler, batch_size=2)
    rb.extend(step_rows([(0, 0, True, True, 0), (1, 0, False, False, 0)]))
    if quick_check_first:  # only the quick check sees the pair whole (too few successes for a scan)
        assert not rb.can_sample()
    else:
        sampler.omega_status(rb.storage)
    rb.extend(step_rows([(2, 0, False, False, 1), (1, 1, False, False, 0)]))  # row 0 reset alone: pair 1
    rb.extend(step_rows([(2, 1, True, True, 1), (1, 2, True, True, 0)]))  # overwrites trajectory 0 whole
    assert not rb.can_sample()  # 2 (a single) and 1 (half of pair 0): not a whole Ω
    assert sampler.omega_status(rb.storage)["num_successes"] == 1
    rb.extend(step_rows([(3, 0, True, True, 2), (4, 0, True, True, 2)]))  # a whole pair
    assert sorted(traj_summary(rb.sample())) == [3, 4]


def test_mirrored_streams_give_whole_trajectories_and_whole_pairs():
    """Random mirrored collector streams (4 env rows in 2 pairs, a row that ends alone starts its
    own pair id), small circular storages that overwrite: the quick check answers as the full scan,
    and every Ω holds whole trajectories and whole pairs, none returned twice."""
    omegas = 0
    for seed in range(24):
        rng = random.Random(seed)
        n = rng.choice([2, 4])
        kwargs = dict(num_trajectories=n, success_fraction=rng.choice([0.8, 1.0]) if n == 4 else 1.0,
                      mirrored=True, max_staleness=rng.choice([0, 1]), in_flight_only=rng.choice([False, True]))
        quick, full = SuccessRatioSampler(**kwargs), SuccessRatioSampler(**kwargs)
        full._cannot_fill_yet = lambda storage: False
        size = rng.choice([8, 12, 20, 200])
        rb_q, rb_f = make_rb(quick, size=size), make_rb(full, size=size)
        length, outcome, members, used = {}, {}, {}, set()
        cur, pair_of, next_tid, next_pair = [None] * 4, [0, 0, 1, 1], 0, 2
        p_success = rng.random()

        def start(e):
            nonlocal next_tid
            length[next_tid], outcome[next_tid] = rng.randint(1, 4), rng.random() < p_success
            cur[e], next_tid = [next_tid, 0], next_tid + 1
            members.setdefault(pair_of[e], set()).add(cur[e][0])

        for e in range(4):
            start(e)
        for _ in range(120):
            batch = []
            for e in range(4):
                tid, t = cur[e]
                last = t == length[tid] - 1
                batch.append((tid, t, last, last and outcome[tid], pair_of[e]))
                cur[e][1] += 1
            ended = [e for e in range(4) if cur[e][1] == length[cur[e][0]]]
            for e in (0, 2):  # a pair restarts together only if both rows ended at once
                if e in ended and e + 1 in ended:
                    pair_of[e] = pair_of[e + 1] = next_pair
                    next_pair += 1
                else:
                    for r in (e, e + 1):
                        if r in ended:
                            pair_of[r], next_pair = next_pair, next_pair + 1
            for e in ended:
                start(e)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # unscanned overwrites of the small storages
                rb_q.extend(step_rows(batch))
                rb_f.extend(step_rows(batch))
            answer = rb_q.can_sample()
            assert answer == rb_f.can_sample()
            if not answer:
                continue
            a, b = rb_q.sample(), rb_f.sample()
            assert a["collector", "traj_ids"].tolist() == b["collector", "traj_ids"].tolist()
            summary = traj_summary(a)
            assert len(summary) == n and not used & set(summary)
            used |= set(summary)
            for tid, (steps, _) in summary.items():
                assert steps == list(range(length[tid])), (seed, tid, steps)
            pairs = {int(p) for p in a["mirror_pair_id"].flatten()}
            assert set(summary) == set().union(*(members[p] for p in pairs)), (seed, summary, pairs)
            omegas += 1
            quick.update_policy_version()
            full.update_policy_version()
    assert omegas > 50  # the streams do fill Ω


def test_mirrored_singletons_and_missing_key():
    sampler = SuccessRatioSampler(num_trajectories=4, success_fraction=1.0, mirrored=True)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 1, True), (1, 1, True), (2, 1, True), (3, 1, True)], pair=[0, 1, 1, 2]))
    assert sorted(traj_summary(rb.sample())) == [0, 1, 2, 3]
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0, mirrored=True)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 1, True), (1, 1, True)]))
    with pytest.raises(KeyError, match="mirror_pair_id"):
        rb.sample()
    with pytest.raises(ValueError, match="num_trajectories=5 is odd"):
        SuccessRatioSampler(num_trajectories=6 - 1, success_fraction=1.0, mirrored=True)


def test_a_pair_fills_omega_when_the_greedy_pick_ends_one_short():
    # successes: pairs (0, 1) and (2, 3), then a newer single 4; the newest-first pick takes 4 and
    # one pair (3 of 4) and the other pair no longer fits: the single makes way for it
    sampler = SuccessRatioSampler(num_trajectories=4, success_fraction=1.0, mirrored=True)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 1, True), (1, 1, True), (2, 1, True), (3, 1, True), (4, 1, True)],
                     pair=[10, 10, 11, 11, 12]))
    assert rb.can_sample()
    assert sorted(traj_summary(rb.sample())) == [0, 1, 2, 3]
    # ten successful pairs and a failed single, |Omega| = 10 with room for 2 failures
    sampler = SuccessRatioSampler(num_trajectories=10, success_fraction=0.8, mirrored=True)
    rb = make_rb(sampler)
    trajs = [(t, 1, True) for t in range(20)] + [(20, 1, False)]
    rb.extend(chunks(trajs, pair=[t // 2 for t in range(20)] + [99]))
    omega = traj_summary(rb.sample())
    assert len(omega) == 10 and 20 not in omega  # five whole pairs


def test_a_broken_member_takes_its_partner_with_it():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0, mirrored=True)
    rb = make_rb(sampler, size=3)
    for tid in (0, 1, 0):  # slots 0, 1, 2: trajectory 0 around its partner 1 (pair 7)
        rb.extend(chunks([(tid, 1, None)], pair=[7]))
    assert sampler.omega_status(rb.storage)["num_incomplete"] == 2
    rb.extend(chunks([(1, 1, True)], pair=[7]))  # slot 0: 1 ends whole, 0 loses its first chunk
    status = sampler.omega_status(rb.storage)
    # 0 is broken, and 1 goes with it instead of standing alone as a split pair
    assert status["num_dropped_broken"] == 2 and status["num_successes"] == 0


def test_a_running_trajectory_overwritten_whole_is_broken():
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = make_rb(sampler, size=4)
    scan = lambda: sampler.omega_status(rb.storage)  # noqa: E731  (a full scan after each write)
    rb.extend(chunks([(0, 2, None)]))  # slots 0, 1
    scan()
    rb.extend(chunks([(1, 2, None)]))  # slots 2, 3
    scan()
    rb.extend(chunks([(2, 2, None)]))  # slots 0, 1: every chunk of trajectory 0 is gone
    assert scan()["num_dropped_broken"] == 1
    rb.extend(chunks([(0, 1, True)]))  # slot 2: its tail ends, not a whole trajectory (and 1 loses its start)
    with pytest.raises(OmegaNotReady):
        rb.sample()
    assert scan()["num_dropped_broken"] == 2


def test_an_overwrite_no_scan_saw_warns():
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = make_rb(sampler, size=6)
    rb.extend(chunks([(0, 4, None), (1, 2, None)]))
    with pytest.warns(UserWarning, match="no can_sample / sample had seen"):
        rb.extend(chunks([(2, 2, None)]))


def test_collector_batches_must_be_flattened_before_extend():
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = make_rb(sampler)
    data = chunks([(0, 3, True), (1, 3, True)]).reshape(2, 3)  # [envs, T], not reshaped
    rb.extend(data)
    with pytest.raises(ValueError, match=r"extend the buffer with data.reshape\(-1\)"):
        rb.sample()
    assert sampler.state_dict()["num_consumed"] == 0  # refused before anything was consumed


def test_a_reused_trajectory_id_is_refused():
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 2, False)]))
    rb.extend(chunks([(0, 3, True)]))  # another episode under the same id
    with pytest.raises(ValueError, match="trajectory id 0 has chunks stored after its done chunk"):
        rb.can_sample()


def test_prefetching_buffer_draws_omega_only_when_asked():
    # a prefetched Omega would be drawn before the update it should follow
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0, max_staleness=0)
    rb = ReplayBuffer(storage=LazyTensorStorage(100), sampler=sampler, batch_size=2, prefetch=1)
    rb.extend(chunks([(t, 1, True) for t in range(4)]))
    assert sorted(traj_summary(rb.sample())) == [2, 3]
    sampler.update_policy_version()
    rb.extend(chunks([(4, 1, True), (5, 1, True)]))
    assert sorted(traj_summary(rb.sample())) == [4, 5]  # the current policy's, not 0 and 1


def test_discard_stored_with_versions_from_the_data():
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0, max_staleness=1,
                                  version_key="policy_version")
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 1, True), (1, 1, None)], version=[0, 0]))
    assert sampler.discard_stored() == 0  # the version is the collector's: it stays
    rb.extend(chunks([(1, 1, True)], version=[0]))  # started before the call: dropped
    assert not rb.can_sample()
    restored = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0, max_staleness=1,
                                   version_key="policy_version")
    restored.load_state_dict(sampler.state_dict())
    assert restored.state_dict()["discard_before"] == sampler.state_dict()["discard_before"] == 2
    sampler.update_policy_version(1)
    rb.extend(chunks([(2, 2, True)], version=[0]))  # ran across one update: kept as usual
    assert sorted(traj_summary(rb.sample())) == [2]


def test_success_only_feedback():
    sampler = SuccessRatioSampler(num_trajectories=5, feedback="success_only")
    rb = make_rb(sampler)
    rb.extend(chunks([(t, 1, t != 2) for t in range(6)]))
    fb = sorted(v[1][0] for v in traj_summary(rb.sample()).values())
    assert fb == [0.0, 1.0, 1.0, 1.0, 1.0]


def test_tensordict_replay_buffer_and_info():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    rb = make_rb(sampler, cls=TensorDictReplayBuffer)
    rb.extend(chunks([(0, 2, True), (1, 3, True)]))
    omega, info = rb.sample(return_info=True)
    assert omega["feedback"].tolist() == [1.0] * 5
    assert info["feedback"].tolist() == [1.0] * 5
    assert omega["index"].tolist() == list(range(5))


def test_fill_timeout():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0, max_episodes_without_fill=5)
    rb = make_rb(sampler)
    rb.extend(chunks([(t, 1, False) for t in range(4)]))
    assert not rb.can_sample()
    rb.extend(chunks([(t, 1, False) for t in range(4, 8)]))
    with pytest.raises(OmegaFillTimeout, match="8 episodes"):
        rb.can_sample()
    with pytest.raises(OmegaFillTimeout, match="Successes are not coming"):
        rb.sample()


def test_fill_resets_episode_counter():
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0, max_episodes_without_fill=3)
    rb = make_rb(sampler)
    for start in range(0, 12, 3):
        rb.extend(chunks([(start, 1, False), (start + 1, 1, False), (start + 2, 1, True)]))
        omega = rb.sample()  # a success every 3 episodes: never times out
        assert list(traj_summary(omega)) == [start + 2]
        assert sampler.omega_status(rb.storage)["episodes_since_fill"] == 0


def test_a_broken_trajectory_stays_dropped_when_it_goes_on():
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = make_rb(sampler, size=6)
    rb.extend(chunks([(0, 4, None), (1, 2, None)]))  # slots 0-5
    assert not rb.can_sample()
    rb.extend(chunks([(2, 2, None)]))  # overwrites slots 0, 1: traj 0's start
    assert not rb.can_sample()  # this scan drops traj 0 as broken
    rb.extend(chunks([(0, 1, True)]))  # traj 0 ends: its tail alone is not a trajectory
    assert not rb.can_sample()
    with pytest.raises(OmegaNotReady):
        rb.sample()
    assert sampler.omega_status(rb.storage)["num_dropped_broken"] == 1


def test_overwritten_start_is_dropped():
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = make_rb(sampler, size=6)
    rb.extend(chunks([(0, 4, None), (1, 2, None)]))  # slots 0-5
    assert not rb.can_sample()
    rb.extend(chunks([(1, 1, True)]))  # overwrites slot 0 (traj 0's first chunk)
    rb.extend(chunks([(0, 1, True)]))  # traj 0 ends, but its start is gone (slot 1 overwritten)
    omega = rb.sample()
    assert sorted(traj_summary(omega)) == [1]
    assert sampler.omega_status(rb.storage)["num_dropped_broken"] == 1
    with pytest.raises(OmegaNotReady):
        rb.sample()


def test_counters_carry_over_to_a_new_sampler():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 2, True), (1, 2, True), (2, 2, True)]))
    rb.sample()
    assert sampler.counters() == {"num_consumed": 2, "num_dropped_stale": 0, "num_dropped_broken": 0}
    fresh = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    fresh.load_counters(sampler.counters())
    assert fresh.counters() == sampler.counters()
    rb2 = make_rb(fresh)
    rb2.extend(chunks([(5, 2, True), (6, 2, True)]))
    rb2.sample()
    assert fresh.counters()["num_consumed"] == 4  # counted on from the loaded totals
    fresh.load_counters({"num_dropped_stale": 7})  # a name left out stays as it is
    assert fresh.counters() == {"num_consumed": 4, "num_dropped_stale": 7, "num_dropped_broken": 0}


def test_state_dict_round_trip(tmp_path):
    def build():
        sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
        return sampler, make_rb(sampler)

    sampler, rb = build()
    rb.extend(chunks([(0, 2, True), (1, 2, True), (2, 2, None)]))
    sampler.update_policy_version()
    rb.extend(chunks([(3, 2, True), (2, 1, True), (4, 1, True)]))
    rb.sample()  # consumes two
    # sampler state_dict
    sampler2, rb2 = build()
    rb2.load_state_dict(rb.state_dict())
    assert sampler2.policy_version == 1
    assert sampler2.state_dict()["live"].tolist() == sampler.state_dict()["live"].tolist()
    expected = sorted(traj_summary(rb.sample()))
    assert sorted(traj_summary(rb2.sample())) == expected
    # dumps / loads on disk
    sampler, rb = build()
    rb.extend(chunks([(0, 2, True), (1, 2, True), (2, 2, True), (3, 1, True)]))
    rb.sample()
    rb.dumps(tmp_path / "rb")
    sampler3, rb3 = build()
    rb3.loads(tmp_path / "rb")
    assert sorted(traj_summary(rb3.sample())) == sorted(traj_summary(rb.sample()))
    sampler.dumps(tmp_path / "sampler")
    sampler4 = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    sampler4.loads(tmp_path / "sampler")
    assert sampler4.state_dict()["live"].tolist() == sampler.state_dict()["live"].tolist()
    with pytest.raises(ValueError, match="num_trajectories"):
        SuccessRatioSampler(num_trajectories=3, success_fraction=1.0).load_state_dict(
            sampler.state_dict()
        )
    for other in (dict(max_staleness=0), dict(in_flight_only=True), dict(success_fraction=0.9)):
        name = next(iter(other))
        with pytest.raises(ValueError, match=name):
            SuccessRatioSampler(num_trajectories=2, **{"success_fraction": 1.0, **other}).load_state_dict(
                sampler.state_dict())


def test_empty_buffer():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    rb = make_rb(sampler)
    assert not rb.can_sample()
    with pytest.raises(OmegaNotReady, match="empty"):
        rb.sample()
    rb.extend(chunks([(0, 1, True), (1, 2, None)]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rb.empty()  # the writer handed the storage over: the sampler knows what was running
    assert sampler.forget_running() == 1
    with pytest.raises(OmegaNotReady, match="empty"):
        rb.sample()
    # a sampler whose storage was never handed over (written outside a TorchRL writer) says so
    blind = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    blind.extend(torch.arange(2))
    with pytest.warns(UserWarning, match="emptied before any can_sample / sample saw its storage"):
        blind._empty()



def test_an_episode_running_at_an_empty_is_not_returned_without_its_start():
    """rb.empty() after each update is TorchRL's usual on-policy loop: an episode running then goes
    on in the next batches, and what it adds is not a whole trajectory."""
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 2, True), (1, 2, True), (2, 3, None)]))
    assert sorted(traj_summary(rb.sample())) == [0, 1]
    sampler.update_policy_version()
    rb.empty()
    tail = chunks([(2, 2, True), (3, 2, True), (4, 1, True)])
    tail["step"][:2] += 3
    rb.extend(tail)
    omega = traj_summary(rb.sample())
    assert sorted(omega) == [3, 4]  # not trajectory 2's steps 3, 4
    assert sampler.omega_status(rb.storage)["num_dropped_broken"] == 1
    # a later episode under no suspicion is whole again
    rb.extend(chunks([(5, 2, True), (6, 2, True)]))
    assert sorted(traj_summary(rb.sample())) == [5, 6]



def test_forget_running_lets_a_fresh_collector_reuse_the_ids_running_at_an_empty():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 2, True), (1, 3, None)]))  # trajectory 1 is running at the empty
    assert not rb.can_sample()
    rb.empty()
    assert sampler.forget_running() == 1
    # a new collector numbers from 0 again: its trajectory 1 is a whole new episode
    rb.extend(chunks([(0, 2, True), (1, 2, True)]))
    assert sorted(traj_summary(rb.sample())) == [0, 1]
    assert sampler.omega_status(rb.storage)["num_dropped_broken"] == 0
    # only right after the empty: once something is written it may be the tails themselves
    rb.extend(chunks([(2, 2, None)]))
    rb.empty()
    rb.extend(chunks([(2, 1, True)]))
    with pytest.raises(RuntimeError, match="1 chunks were written since the buffer was emptied"):
        sampler.forget_running()


def test_one_extend_larger_than_the_storage_warns():
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = make_rb(sampler, size=4)
    with pytest.warns(UserWarning, match="no can_sample / sample had seen"):
        rb.extend(chunks([(0, 3, True), (1, 3, True)]))  # 6 chunks into 4 slots: it overwrote itself


def test_storages_it_cannot_read_are_refused_by_name():
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = ReplayBuffer(sampler=sampler, batch_size=1)  # TorchRL's default: a ListStorage
    rb.extend(chunks([(0, 2, True)]))
    with pytest.raises(TypeError, match="TensorStorage.*got ListStorage.*LazyTensorStorage"):
        rb.can_sample()
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = ReplayBuffer(storage=LazyTensorStorage(8, ndim=2), sampler=sampler, batch_size=1)
    with pytest.raises(ValueError, match="1-D storage of chunks: build it with ndim=1"):
        rb.extend(chunks([(0, 2, True), (1, 2, True)]).reshape(2, 2))


def test_iterating_the_buffer_yields_the_omegas_that_fill_then_stops():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    rb = make_rb(sampler)
    rb.extend(chunks([(i, 2, True) for i in range(5)] + [(5, 3, None)]))
    assert rb.can_sample()
    omegas = [sorted(traj_summary(o)) for o in rb]
    assert omegas == [[3, 4], [1, 2]]  # newest first; trajectory 0 alone cannot fill one
    assert list(rb) == []
    rb.extend(chunks([(6, 1, True)]))
    assert [sorted(traj_summary(o)) for o in rb] == [[0, 6]]
    # no can_sample / sample before the loop: the writer handed the storage over at the extend,
    # so the loop stops at once (the first draw used to raise OmegaNotReady)
    fresh = make_rb(SuccessRatioSampler(num_trajectories=2, success_fraction=1.0))
    fresh.extend(chunks([(0, 1, True), (1, 2, None)]))
    assert list(fresh) == []
    fresh.extend(chunks([(2, 1, True)]))
    assert [sorted(traj_summary(o)) for o in fresh] == [[0, 2]]
    # an empty buffer has had no write: its first draw says it is empty
    with pytest.raises(OmegaNotReady, match="empty"):
        list(make_rb(SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)))


def test_the_sampler_pickles_after_a_scan():
    import copy
    import pickle

    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 2, True)]))
    assert rb.can_sample()
    clone = pickle.loads(pickle.dumps(sampler))
    assert clone.state_dict()["write_count"] == 2
    deep = copy.deepcopy(sampler)
    assert deep.state_dict()["write_count"] == 2 and torch.equal(deep.state_dict()["live"], sampler.state_dict()["live"])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_trajectories=3, success_fraction=0.8), r"\|S\| > 2\|F\|"),
        (dict(num_trajectories=10, success_fraction=0.5), r"\|S\| > 2\|F\|"),
        (dict(num_trajectories=10, success_fraction=0.6), r"\|S\| > 2\|F\|"),
        (dict(num_trajectories=0), "num_trajectories"),
        (dict(success_fraction=0.0), "success_fraction"),
        (dict(success_fraction=1.2), "success_fraction"),
        (dict(feedback="binary"), "feedback"),
        (dict(max_staleness=-1), "max_staleness"),
        (dict(in_flight_only="yes"), "in_flight_only must be a bool"),
        (dict(max_episodes_without_fill=0), "max_episodes_without_fill"),
    ],
)
def test_bad_configs(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SuccessRatioSampler(**kwargs)


@pytest.mark.parametrize("n, frac, target", [(1, 0.8, (1, 0)), (5, 0.8, (4, 1)), (10, 0.8, (8, 2)), (2, 0.8, (2, 0))])
def test_valid_targets(n, frac, target):
    sampler = SuccessRatioSampler(num_trajectories=n, success_fraction=frac)
    assert (sampler.num_successes_target, sampler.num_failures_target) == target


@pytest.mark.filterwarnings("ignore:Got conflicting batch_sizes")
def test_bad_batch_size_and_missing_traj_key():
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 1, True), (1, 1, True)]))
    with pytest.raises(ValueError, match="counts trajectories"):
        rb.sample(64)
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 1, True)]).exclude(("collector", "traj_ids")))
    with pytest.raises(KeyError, match="traj_ids"):
        rb.sample()


def test_mirrored_end_to_end_with_collector():
    """TrajectoryPerturbation(mirrored=True) + Collector + SuccessRatioSampler(mirrored=True)."""
    from torchrl.collectors import Collector
    from torchrl.envs import TransformedEnv

    from torchrl_oes.testing import ToyChunkEnv, ToyChunkPolicy
    from torchrl_oes.transforms import TrajectoryPerturbation

    env = TransformedEnv(
        ToyChunkEnv(
            batch_size=(4,), task="match", max_chunks=1, radius=1.2, target_chunk=torch.zeros(4, 2)
        ),
        TrajectoryPerturbation(sigma=0.4, seed=0, mirrored=True),
    )
    policy = ToyChunkPolicy(2, 4, 2, generator=torch.Generator().manual_seed(0))
    collector = Collector(
        env, policy, frames_per_batch=8, total_frames=8 * 6, auto_register_policy_transforms=False
    )
    sampler = SuccessRatioSampler(num_trajectories=4, success_fraction=0.75, mirrored=True)
    rb = make_rb(sampler)
    sampled = 0
    for data in collector:
        rb.extend(data.reshape(-1))
        while rb.can_sample():
            omega = rb.sample()
            sampled += 1
            pair = omega["mirror_pair_id"].squeeze(-1)
            eps = omega["next", "action_noise"]
            for p in pair.unique():
                members = eps[pair == p]
                assert members.shape[0] == 2  # one chunk per episode, two episodes per pair
                torch.testing.assert_close(members[0], -members[1])
    collector.shutdown()
    assert sampled >= 1


def test_the_status_needs_no_failure_that_is_not_there():
    sampler = SuccessRatioSampler(num_trajectories=5, success_fraction=0.8)  # 4:1
    rb = make_rb(sampler)
    rb.extend(chunks([(0, 2, True), (1, 1, True)]))
    assert not rb.can_sample()
    status = sampler.last_status
    assert (status["needed_successes"], status["needed_failures"]) == (5, 0)  # what the next Omega takes
    rb.extend(chunks([(2, 1, False)]))
    assert not rb.can_sample()
    assert (sampler.last_status["needed_successes"], sampler.last_status["needed_failures"]) == (4, 1)


def test_a_storage_filled_outside_the_sampler_is_adopted_once():
    # slots written without the extend hook (a pre-filled storage) are adopted at the first scan,
    # then used once like any other: a second Omega does not return them again
    storage = LazyTensorStorage(100)
    storage.set(torch.arange(8), chunks([(0, 2, True), (1, 2, True), (2, 2, True), (3, 2, True)]))
    sampler = SuccessRatioSampler(num_trajectories=2, success_fraction=1.0, max_staleness=0)
    rb = ReplayBuffer(storage=storage, sampler=sampler, batch_size=2)
    first = set(traj_summary(rb.sample()))
    second = set(traj_summary(rb.sample()))
    assert len(first) == len(second) == 2 and not first & second
    with pytest.raises(OmegaNotReady):
        rb.sample()
    # adopted slots carry the version of the scan that adopted them and go stale like written ones
    storage.set(torch.arange(8, 12), chunks([(4, 2, True), (5, 2, True)]))
    assert rb.can_sample()  # adopted at this policy version
    sampler.update_policy_version()
    assert not rb.can_sample()  # max_staleness=0: the next version drops them


def test_a_prefilled_storage_that_wrapped_is_adopted_in_write_order():
    """Writes that wrapped around a full storage before the sampler saw it: the newest come first,
    and the oldest trajectory, which may have lost its first chunks to the wrap, is not returned."""
    from torchrl.data import RandomSampler

    storage = LazyTensorStorage(6)
    filler = ReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=1)
    filler.extend(chunks([(0, 2, True), (1, 2, True)]))  # slots 0-3
    filler.extend(chunks([(2, 2, True), (3, 3, True)]))  # slots 4, 5, 0, 1, 2: trajectory 1 keeps step 1 only
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = ReplayBuffer(storage=storage, sampler=sampler, batch_size=1)
    taken = [traj_summary(rb.sample()) for _ in range(2)]
    assert [list(t) for t in taken] == [[3], [2]]  # the newest first
    assert [t[k][0] for t, k in zip(taken, (3, 2))] == [[0, 1, 2], [0, 1]]
    with pytest.raises(OmegaNotReady):
        rb.sample()  # trajectory 1 ([1] only) is never returned


def test_a_prefilled_storage_whose_last_write_ended_on_its_last_slot_still_drops_its_oldest():
    """8 writes into 4 slots end on the last slot: slot order is write order, but trajectory 0
    (steps 0..5) keeps only steps 4, 5, and nothing tells it from a whole one."""
    from torchrl.data import RandomSampler

    storage = LazyTensorStorage(4)
    filler = ReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=1)
    data = chunks([(0, 6, True), (1, 1, True)])
    filler.extend(data[:3])
    filler.extend(torch.cat([data[3:], chunks([(2, 1, True)])]))
    assert storage["collector", "traj_ids"].tolist() == [0, 0, 1, 2]
    sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
    rb = ReplayBuffer(storage=storage, sampler=sampler, batch_size=1)
    assert [list(traj_summary(rb.sample())) for _ in range(2)] == [[2], [1]]
    with pytest.raises(OmegaNotReady):
        rb.sample()


def test_a_restored_sampler_knows_which_writes_were_already_scanned():
    import warnings

    def run(restore):
        sampler = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0)
        rb = make_rb(sampler, size=4)
        rb.extend(chunks([(0, 4, None)]))  # one running trajectory fills the storage
        assert not rb.can_sample()  # scanned: its chunks were seen
        if restore:
            again = make_rb(SuccessRatioSampler(num_trajectories=1, success_fraction=1.0), size=4)
            again.load_state_dict(rb.state_dict())
            rb = again
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            rb.extend(chunks([(1, 2, True)]))  # overwrites two chunks that a scan had seen
        return [str(w.message) for w in caught if "overwrote chunks" in str(w.message)]

    assert run(restore=False) == [] and run(restore=True) == []
    # the no-bound staleness reads as None in the mismatch message, not as its stored -1
    state = SuccessRatioSampler(num_trajectories=1, success_fraction=1.0, max_staleness=None).state_dict()
    with pytest.raises(ValueError, match=r"max_staleness=None in the state dict, 1 in this sampler"):
        SuccessRatioSampler(num_trajectories=1, success_fraction=1.0, max_staleness=1).load_state_dict(state)


def test_mirrored_omega_fills_whenever_some_mix_of_pairs_and_singles_does():
    # against an exhaustive search over which groups to take: a pick exists -> the sampler finds
    # one, with as many failures as any (up to the target) and the target's hard limit kept
    import random

    rng = random.Random(0)
    sampler = SuccessRatioSampler(num_trajectories=10, success_fraction=0.8, mirrored=True)
    checked = 0
    for _ in range(600):
        groups, last = [], 0
        for _ in range(rng.randint(3, 9)):
            group = []
            for _ in range(rng.choice([1, 2, 2])):
                last += 1
                group.append({"tid": last, "slots": torch.tensor([last]), "success": rng.random() < 0.75,
                              "last": last, "versions": (0, 0)})
            groups.append(group)
        best = None  # the most failures of any feasible pick
        for mask in range(1 << len(groups)):
            taken = [t for i, g in enumerate(groups) if mask >> i & 1 for t in g]
            fails = sum(not t["success"] for t in taken)
            if len(taken) == 10 and fails <= 2:
                best = fails if best is None else max(best, fails)
        omega = sampler._select(groups)
        assert (omega is None) == (best is None)
        if omega is not None:
            checked += 1
            tids = {t["tid"] for t in omega}
            assert len(omega) == 10 and sum(not t["success"] for t in omega) == best
            assert all({t["tid"] for t in g} <= tids or not {t["tid"] for t in g} & tids for g in groups)  # pairs whole
    assert checked > 100
