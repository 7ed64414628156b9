"""SuccessStepCheck: backtracking a step from the online success rate of the episodes after it."""
from __future__ import annotations

import pytest
import torch

from tensordict import TensorDict

from torchrl_oes.online_es import JudgeWindow, SuccessStepCheck


def _stepped(check, param, delta):
    """One 'optimizer step' of +delta, recorded the way the loop records it."""
    check.before_step()
    with torch.no_grad():
        param.add_(delta)
    check.after_step()


def test_rejection_threshold_is_z_standard_errors():
    # 0.8 vs 0.7 on 400 episodes each: se = 0.0304, the drop is 3.3 se
    assert SuccessStepCheck.rejects(0.8, 400, 0.7, 400, z=2.0)
    assert not SuccessStepCheck.rejects(0.8, 400, 0.7, 400, z=4.0)
    assert not SuccessStepCheck.rejects(0.8, 400, 0.78, 400, z=2.0)  # within the noise
    assert not SuccessStepCheck.rejects(0.8, 400, 0.9, 400, z=0.0)  # better is never rejected


def test_a_worse_step_is_shrunk_then_reverted_and_a_better_one_kept():
    param = torch.nn.Parameter(torch.tensor([1.0, -2.0]))
    origin = param.detach().clone()
    check = SuccessStepCheck([param], z=2.0, shrink=0.5, max_retries=2)
    assert check.judge(80, 100) == "accept"  # the first measurement: nothing to compare with
    step = torch.tensor([0.4, 0.8])
    _stepped(check, param, step)
    assert check.judge(50, 100) == "backtrack"
    torch.testing.assert_close(param.detach(), origin + 0.5 * step)
    assert check.judge(55, 100) == "backtrack"
    torch.testing.assert_close(param.detach(), origin + 0.25 * step)
    assert check.judge(60, 100) == "revert"  # the third rejection in a row: back to θ0
    torch.testing.assert_close(param.detach(), origin)
    assert check.num_rejected == 3 and check.scale == 0.0
    # back at θ0 the next measurement is a fresh rate for θ0, accepted whatever it is
    assert check.judge(30, 100) == "accept"
    torch.testing.assert_close(param.detach(), origin)
    # a step from there that does as well (or better) stays where the optimizer put it
    _stepped(check, param, -step)
    assert check.judge(33, 100) == "accept"
    torch.testing.assert_close(param.detach(), origin - step)
    assert check.retries == 0 and check.scale == 1.0 and check.num_rejected == 3


def test_the_reference_is_the_accepted_point():
    param = torch.nn.Parameter(torch.zeros(3))
    check = SuccessStepCheck([param], z=2.0)
    assert check.judge(300, 400) == "accept"
    _stepped(check, param, torch.ones(3))
    assert check.judge(360, 400) == "accept"  # better: 0.9 is the new reference
    _stepped(check, param, torch.ones(3))
    # 0.8 is above the first point's 0.75 but 4 se below the accepted 0.9: rejected
    assert check.judge(320, 400) == "backtrack"
    torch.testing.assert_close(param.detach(), torch.full((3,), 1.5))


def test_state_dict_round_trip_continues_the_same_way():
    def run(resume_after: int | None):
        param = torch.nn.Parameter(torch.tensor([0.5]))
        check = SuccessStepCheck([param], z=2.0, max_retries=1)
        verdicts = []
        script = [(80, 100), "step", (40, 100), (45, 100), (50, 100), "step", (20, 100)]
        for i, item in enumerate(script):
            if item == "step":
                _stepped(check, param, torch.tensor([1.0]))
            else:
                verdicts.append(check.judge(*item))
            if i == resume_after:
                state = check.state_dict()
                param2 = torch.nn.Parameter(param.detach().clone())
                check = SuccessStepCheck([param2], z=2.0, max_retries=1)
                check.load_state_dict(state)
                param = param2
        return verdicts, float(param.detach())

    assert run(None) == run(2) == run(3)
    assert run(None)[0] == ["accept", "backtrack", "revert", "accept", "backtrack"]
    # a state means its own reference mode: loaded into a check of the other mode it is refused
    best = SuccessStepCheck([torch.nn.Parameter(torch.zeros(1))], reference="best")
    best.judge(80, 100)
    with pytest.raises(ValueError, match="saved with reference='best'.*reference='last'"):
        SuccessStepCheck([torch.nn.Parameter(torch.zeros(1))]).load_state_dict(best.state_dict())


@pytest.mark.parametrize("kwargs, match", [
    ({"z": -1.0}, "z must be >= 0"),
    ({"shrink": 1.0}, "shrink must be in"),
    ({"max_retries": -1}, "max_retries must be"),
])
def test_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SuccessStepCheck([torch.nn.Parameter(torch.zeros(1))], **kwargs)
    with pytest.raises(ValueError, match="no parameters"):
        SuccessStepCheck([])
    check = SuccessStepCheck([torch.nn.Parameter(torch.zeros(1))])
    with pytest.raises(ValueError, match="3 successes of 2 episodes"):
        check.judge(3, 2)
    with pytest.raises(RuntimeError, match="without before_step"):
        check.after_step()


def test_best_reference_catches_a_decline_spread_over_steps():
    """Training seed 4 at Adam 1e-4, the recorded rates: each step within the noise of the last."""
    rates = [(321, 480), (319, 452), (320, 425), (320, 452), (320, 489)]  # 0.669 .. 0.753 .. 0.654

    def verdicts(reference):
        param = torch.nn.Parameter(torch.zeros(1))
        check = SuccessStepCheck([param], z=2.0, reference=reference)
        out = []
        for s, n in rates:
            out.append(check.judge(s, n))
            if out[-1] == "accept":
                _stepped(check, param, torch.ones(1))
        return out

    assert verdicts("last") == ["accept"] * 5
    assert verdicts("best") == ["accept"] * 4 + ["backtrack"]  # 3.3 se below the best, 0.753


def test_best_reference_is_reset_by_a_revert():
    param = torch.nn.Parameter(torch.zeros(1))
    check = SuccessStepCheck([param], z=2.0, max_retries=0, reference="best")
    assert check.judge(360, 400) == "accept"  # 0.90
    _stepped(check, param, torch.ones(1))
    assert check.judge(300, 400) == "revert"  # max_retries = 0: straight back
    assert check.judge(320, 400) == "accept"  # θ0 measured again: 0.80 is the new reference
    _stepped(check, param, torch.ones(1))
    assert check.judge(318, 400) == "accept"  # 0.795: fine against 0.80, not against the old 0.90
    with pytest.raises(ValueError, match="reference must be last or best"):
        SuccessStepCheck([param], reference="max")


def test_a_settled_point_is_not_tested_again():
    # the run's last step passed the final check: a resumed run with more updates measures that
    # point again and steps from it, rather than judging the same step a second time
    param = torch.nn.Parameter(torch.tensor([1.0]))
    check = SuccessStepCheck([param], z=2.0, shrink=0.5, max_retries=2)
    assert check.judge(80, 100) == "accept"
    _stepped(check, param, torch.tensor([1.0]))
    assert check.judge(78, 100) == "accept"  # the step passed
    check.settle()
    stepped = param.detach().clone()
    assert check.judge(50, 100) == "accept"  # not tested: nothing pending
    torch.testing.assert_close(param.detach(), stepped)
    assert check.num_rejected == 0 and check._reference == (50, 100)
    # without settle the same measurement would have backtracked the accepted step
    other = SuccessStepCheck([torch.nn.Parameter(torch.tensor([1.0]))], z=2.0)
    other.judge(80, 100)
    _stepped(other, other.params[0], torch.tensor([1.0]))
    other.judge(78, 100)
    assert other.judge(50, 100) == "backtrack"


def _batch(traj, done, success):
    """A flat collector batch: one row per chunk."""
    n = len(traj)
    return TensorDict({"collector": {"traj_ids": torch.tensor(traj)},
                       "next": {"done": torch.tensor(done).view(n, 1), "success": torch.tensor(success).view(n, 1)}},
                      batch_size=[n])


class _RenewalEnvs:
    """N envs running episodes back to back: a success ends after 1-3 steps, a failure after 8
    (episodes end at their first success), p = 0.6. One batch = ``steps`` steps of every env."""

    def __init__(self, n, seed=0, p=0.6):
        self.gen = torch.Generator().manual_seed(seed)
        self.n, self.p, self.next_id = n, p, 0
        self.tid, self.left, self.ok = [0] * n, [0] * n, [False] * n
        for e in range(n):
            self._start(e)

    def _start(self, e):
        self.tid[e], self.next_id = self.next_id, self.next_id + 1
        self.left[e] = None  # the outcome is drawn at the episode's first step, with the policy of then

    def _draw(self, e):
        self.ok[e] = bool(torch.rand((), generator=self.gen) < self.p)
        self.left[e] = int(torch.randint(1, 4, (), generator=self.gen)) if self.ok[e] else 8

    def batch(self, steps=2):
        traj, done, success = [], [], []
        for e in range(self.n):  # env-major, time-ordered within an env: a collector batch's reshape(-1)
            for _ in range(steps):
                if self.left[e] is None:
                    self._draw(e)
                self.left[e] -= 1
                traj.append(self.tid[e])
                done.append(self.left[e] == 0)
                success.append(self.ok[e] and self.left[e] == 0)
                if self.left[e] == 0:
                    self._start(e)
        return _batch(traj, done, success)


def _judge_all(envs, window, count, max_batches, *, change=True, on_take=None):
    """Batches of ``envs`` until ``count`` judgements (one as soon as the window allows); each
    ``take()``'s counts go to ``on_take``, then the weights change (unless ``change=False``).
    Returns the counts and the batches run."""
    windows, batches = [], 0
    while len(windows) < count:
        assert batches < max_batches, "the window never became judgeable"
        window.observe(envs.batch())
        batches += 1
        if window.pending[0] > 0 and window.judgeable():
            windows.append(window.take())
            if on_take is not None:
                on_take(*windows[-1])
            if change:
                window.policy_changed()
    return windows, batches


@pytest.mark.parametrize("rule", ["finished", "cohort"])
def test_judge_window_rates_are_unbiased_when_omega_fills_within_a_horizon(rule):
    # the GPU regime: 200 envs, a judgement (and a weight change) as soon as the window allows,
    # every batch or two, well within the 8-step horizon; the policy does not change, so every
    # window should measure p = 0.6. Counting only the episodes begun after the change that
    # finished by the first chance to judge would see mostly the short ones: successes
    envs, window = _RenewalEnvs(200), JudgeWindow(rule)
    windows, batches = _judge_all(envs, window, 30, 300)
    episodes, successes = (sum(w[i] for w in windows[1:]) for i in (0, 1))
    assert abs(successes / episodes - 0.6) < 0.03, (successes, episodes)
    if rule == "cohort":  # one cohort per change: its episodes began in one batch, waited for up to 8 steps
        assert window.num_left_out > 0 and batches > 30
        assert min(w[0] for w in windows[1:]) >= 50


@pytest.mark.parametrize("rule", ["finished", "cohort"])
def test_judge_window_measures_the_policy_it_judges_when_it_changes(rule):
    # each weight change flips the success rate of the episodes begun after it (0.5 <-> 0.8): a
    # judged window should measure the new rate. "finished" mixes in the episodes in flight at the
    # change, run at the old rate; the cohort does not
    envs, window = _RenewalEnvs(400, seed=2, p=0.5), JudgeWindow(rule)
    errors = []

    def update(episodes, successes):
        errors.append(successes / episodes - envs.p)
        envs.p = 1.3 - envs.p  # the update: new episodes succeed at the other rate

    _judge_all(envs, window, 20, 400, on_take=update)
    mean_abs = sum(abs(e) for e in errors[1:]) / len(errors[1:])
    if rule == "cohort":
        assert mean_abs < 0.05, errors
    else:
        assert mean_abs > 0.1, errors  # pulled toward the previous policy's rate


def test_judge_window_cohort_after_a_judgement_without_a_weight_change_and_across_a_resume():
    # the run's last judgement (oes.step_check.final) takes the counts and changes nothing: the
    # next cohort opens with the same weights, and a state saved then resumes and counts again
    window = JudgeWindow("cohort")
    assert window.judgeable() is False and not window.closed  # nothing finished: it stays open
    window.observe(_batch([0, 1], [True, False], [True, False]))
    assert window.judgeable() is False  # closed, trajectory 1 runs
    window.observe(_batch([2, 1], [False, True], [False, True]))
    assert window.judgeable() and window.take() == (2, 2)
    # trajectory 2 began after the close and is still running: not the next cohort's (it would be a
    # long one, its short siblings already counted out); trajectory 5 begins after the take
    window.observe(_batch([2, 5], [True, True], [False, True]))
    assert window.pending == (1, 1) and window.judgeable() and window.take() == (1, 1)
    state = window.state_dict()
    assert state["closed"] is False
    again = JudgeWindow("cohort")
    again.load_state_dict(state)
    again.observe(_batch([7, 8], [True, True], [True, False]))
    assert again.pending == (2, 1)
    # a state saved closed with nothing pending (before take() reopened it) opens again
    stale = JudgeWindow("cohort")
    stale.load_state_dict({"pending": [0, 0], "closed": True})
    stale.observe(_batch([1], [True], [False]))
    assert stale.pending == (1, 0)
    # a state saved with cohort episodes running drops the cohort's finished part (short ones)
    window.observe(_batch([3, 4], [True, False], [True, False]))
    assert window.judgeable() is False and window.state_dict()["running"] == 1
    left_out = window.num_left_out
    resumed = JudgeWindow("cohort")
    resumed.load_state_dict(window.state_dict())
    assert resumed.pending == (0, 0) and not resumed.closed and resumed.num_left_out == left_out + 1
    resumed.observe(_batch([9], [True], [False]))
    assert resumed.pending == (1, 0)


def test_judge_window_cohort_judged_again_without_a_weight_change_is_unbiased():
    # a loop that judges and keeps the weights (no policy_changed): each next cohort is still fixed
    # by start time, so the pooled rate stays at p
    envs, window = _RenewalEnvs(200, seed=3), JudgeWindow("cohort")
    windows, _ = _judge_all(envs, window, 20, 400, change=False)
    episodes, successes = (sum(w[i] for w in windows) for i in (0, 1))
    assert abs(successes / episodes - 0.6) < 0.03, (successes, episodes)


def test_counting_only_short_windows_of_fresh_episodes_is_biased_and_the_cohort_is_not():
    # what rule="cohort" avoids: the episodes begun after a change that finished within 4 steps
    # are all successes (a failure runs 8 steps); the cohort window, fed the same stream, waits
    # for its episodes to finish and measures p = 0.6
    envs, window = _RenewalEnvs(200, seed=1), JudgeWindow("cohort")
    window.observe(envs.batch())  # warm up: the episodes are mixed in age
    window.take()
    window.policy_changed()
    started = set(envs.tid)
    counted = [0, 0]
    b = envs.batch(steps=4)
    window.observe(b)
    for tid, d, ok in zip(b["collector", "traj_ids"].tolist(), b["next", "done"].reshape(-1).tolist(),
                          b["next", "success"].reshape(-1).tolist()):
        if d and tid not in started:
            counted[0] += 1
            counted[1] += int(ok)
    assert counted[0] > 20 and counted[1] == counted[0]  # the naive count: all successes
    for _ in range(20):
        if window.judgeable():
            break
        window.observe(envs.batch())
    episodes, successes = window.take()
    assert episodes >= 100 and abs(successes / episodes - 0.6) < 0.1, (successes, episodes)


def test_judge_window_cohort_is_fixed_when_it_closes_and_judged_when_it_has_finished():
    window = JudgeWindow("cohort")
    # env rows 0 / 1 run trajectories 0 / 1; trajectory 0 ends first (a success)
    window.observe(_batch([0, 1], [True, False], [True, False]))
    assert window.pending == (1, 1) and not window.judgeable()  # closed: trajectory 1 still runs
    window.observe(_batch([2, 1], [False, True], [False, False]))  # trajectory 2 began after the close
    assert window.judgeable() and window.take() == (2, 1)
    window.policy_changed()  # trajectory 2 is in flight at the change: left out when it ends
    window.observe(_batch([2, 3, 3], [True, False, True], [True, False, False]))
    assert window.pending == (1, 0) and window.num_left_out == 1
    # a closed cohort whose episodes have all finished resumes ready to be judged
    assert window.judgeable()
    again = JudgeWindow("cohort")
    again.load_state_dict(window.state_dict())
    assert again.pending == (1, 0) and again.closed and again.judgeable()
    again.observe(_batch([9], [True], [True]))  # a new episode after the resume is not the closed cohort's
    assert again.pending == (1, 0) and again.num_left_out == 2
    # rule="finished": every finished episode, whenever it began
    finished = JudgeWindow()
    finished.observe(_batch([0, 1], [True, False], [True, False]))
    finished.policy_changed()
    finished.observe(_batch([1], [True], [False]))
    assert finished.judgeable() and finished.take() == (2, 1) and finished.num_left_out == 0


def test_judge_window_errors():
    with pytest.raises(ValueError, match="rule must be one of finished, cohort"):
        JudgeWindow("current")
    batch = _batch([0], [True], [True])
    del batch["collector"]
    with pytest.raises(KeyError, match="traj_ids"):
        JudgeWindow().observe(batch)
