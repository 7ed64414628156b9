"""PlateauRestart (oes.lr_schedule=plateau): a lower lr from the best policy once the online success stalls."""
from __future__ import annotations

import pytest
import torch

from torchrl_oes.online_es import PlateauRestart, SuccessStepCheck


def _setup(**kwargs):
    param = torch.nn.Parameter(torch.tensor([1.0, -1.0]))
    optim = torch.optim.Adam([param], lr=1e-4)
    return param, optim, PlateauRestart([param], optim, **kwargs)


def _move(param, by: float) -> None:
    with torch.no_grad():
        param.add_(by)


def test_a_stall_of_patience_policies_lowers_the_lr_and_restores_the_best_weights():
    param, optim, plateau = _setup(patience=2, gamma=0.3)
    assert not plateau.observe(60, 100, update=0)  # the first policy is the best so far
    _move(param, 1.0)
    assert not plateau.observe(70, 100, update=1)  # better: the new best
    best = param.detach().clone()
    _move(param, 1.0)
    assert not plateau.observe(70, 100, update=2)  # equal is not better: one stalled policy
    assert plateau.wait == 1 and optim.param_groups[0]["lr"] == 1e-4
    _move(param, 1.0)
    assert plateau.observe(65, 100, update=3)  # two in a row: restart
    torch.testing.assert_close(param.detach(), best)
    assert optim.param_groups[0]["lr"] == pytest.approx(3e-5)
    assert plateau.restarts == [{"after_update": 3, "rate": 0.65, "best_update": 1, "best_rate": 0.7,
                                 "lr_from": 1e-4, "lr_to": pytest.approx(3e-5), "restored": True}]
    # the count starts again; a new best found from there resets it
    assert plateau.wait == 0
    assert not plateau.observe(69, 100, update=3)  # the restored best measured again: not a stall
    assert plateau.wait == 0
    _move(param, -0.5)
    assert not plateau.observe(80, 100, update=4)
    assert plateau.best == (80, 100) and plateau.best_update == 4 and plateau.wait == 0


def test_with_patience_one_the_restored_policy_is_measured_then_stepped_not_restarted_again():
    param, optim, plateau = _setup(patience=1, gamma=0.5)
    plateau.observe(80, 100)
    _move(param, 1.0)
    assert plateau.observe(70, 100)  # restart
    assert not plateau.observe(75, 100)  # its re-measurement, below its lucky first one: no restart
    assert len(plateau.restarts) == 1 and optim.param_groups[0]["lr"] == pytest.approx(5e-5)
    _move(param, 1.0)
    assert plateau.observe(70, 100)  # a step from there that does not beat it: the next restart


def test_without_restore_only_the_lr_drops():
    param, optim, plateau = _setup(patience=1, gamma=0.5, restore=False)
    plateau.observe(5, 10)
    _move(param, 2.0)
    moved_to = param.detach().clone()
    assert not plateau.observe(1, 10)  # a restart, but the parameters stay
    torch.testing.assert_close(param.detach(), moved_to)
    assert optim.param_groups[0]["lr"] == pytest.approx(5e-5) and len(plateau.restarts) == 1
    assert not plateau.restarts[0]["restored"]


def test_state_dict_round_trip_continues_the_same_way():
    script = [(50, 100), (60, 100), (55, 100), (58, 100), (40, 100), (39, 100), (61, 100)]

    def run(resume_after):
        param, optim, plateau = _setup(patience=2)
        out = []
        for i, (s, n) in enumerate(script):
            out.append((plateau.observe(s, n, update=i), float(param.detach()[0])))
            _move(param, 1.0)
            if i == resume_after:
                param2 = torch.nn.Parameter(param.detach().clone())
                optim2 = torch.optim.Adam([param2], lr=1e-4)
                optim2.load_state_dict(optim.state_dict())
                plateau2 = PlateauRestart([param2], optim2, patience=2)
                plateau2.load_state_dict(plateau.state_dict())
                param, optim, plateau = param2, optim2, plateau2
        return out, optim.param_groups[0]["lr"], plateau.restarts

    assert run(None) == run(1) == run(2) == run(3)  # run(3): saved right after the restart
    assert [moved for moved, _ in run(None)[0]] == [False, False, False, True, False, False, False]


def test_step_check_restarted_at_the_best_point_accepts_it_and_compares_with_its_rate():
    param = torch.nn.Parameter(torch.zeros(1))
    check = SuccessStepCheck([param], z=2.0)
    assert check.judge(300, 400) == "accept"
    check.before_step()
    _move(param, 1.0)
    check.after_step()
    check.restart_at(360, 400)  # moved elsewhere, known to score 0.9 there
    assert check.judge(200, 400) == "accept"  # no step pending: accepted and re-measured
    check.before_step()
    _move(param, 1.0)
    check.after_step()
    assert check.judge(160, 400) == "backtrack"  # 0.4 against the re-measured 0.5


@pytest.mark.parametrize("kwargs, match", [
    ({"patience": 0}, "patience must be an int >= 1"),
    ({"patience": 1.5}, "patience must be an int >= 1"),
    ({"gamma": 0.0}, r"gamma must be in \(0, 1\]"),
    ({"restore": "yes"}, "restore must be true or false"),
])
def test_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        _setup(**kwargs)
    with pytest.raises(ValueError, match="no parameters"):
        PlateauRestart([], torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0))
    with pytest.raises(ValueError, match="11 successes of 10 episodes"):
        _setup()[2].observe(11, 10)


def test_a_restored_best_measured_higher_keeps_its_own_label():
    """The re-measurement after a restore is of the best policy's own weights: a higher rate updates
    the best rate, not which update's weights they are (nor the weights kept)."""
    param, optim, plateau = _setup(patience=1, gamma=0.5)
    plateau.observe(5, 10, update=0)
    best = param.detach().clone()
    _move(param, 1.0)
    assert plateau.observe(4, 10, update=1)  # a stall: back to update 0's weights
    assert not plateau.observe(6, 10, update=1)  # a caller still counting 1 update
    assert plateau.best == (6, 10) and plateau.best_update == 0
    _move(param, 1.0)
    assert plateau.observe(5, 10, update=2)  # the next restart goes back to update 0's weights
    torch.testing.assert_close(param.detach(), best)
