"""examples/: the scripts a user copies from run and do what their docstrings say (the ManiSkill
one needs an SFT checkpoint: tests/test_oes_recipe.py, which trains a small one)."""
from __future__ import annotations

import pytest
from _scripts import load_script

from torchrl_oes.evaluation import wilson_interval


@pytest.mark.parametrize("seed", [0, 1])
def test_online_es_toy_learns(seed, capsys):
    toy = load_script("examples/online_es_toy.py")
    out = toy.main(["--updates", "20", "--eval-episodes", "400", "--seed", str(seed)])
    (s0, n0), (s1, n1) = out["before"], out["after"]
    assert out["updates"] == 20 and out["episodes"] > 0
    # the unperturbed success rises clear of the base policy's interval
    assert wilson_interval(s1, n1)[0] > wilson_interval(s0, n0)[1], out
    assert "after 20 updates" in capsys.readouterr().out


def test_online_es_toy_control_is_the_same_evaluation():
    """Without updates the evaluation repeats episode for episode (seeded env and latents), so
    before/after differences in the example are the updates' doing."""
    toy = load_script("examples/online_es_toy.py")
    out = toy.main(["--updates", "0", "--eval-episodes", "300"])
    assert out["before"] == out["after"] and out["episodes"] == 0
