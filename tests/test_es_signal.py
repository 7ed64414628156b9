"""benchmarks/es_signal.py: its statistics on gradients with a known signal, and a tiny real run."""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest
import torch
from _scripts import load_script, sft_overrides


@pytest.fixture(scope="module")
def es_signal():
    return load_script("benchmarks/es_signal.py")


def _outcomes(n, rate, gen):
    return torch.rand(n, generator=gen) < rate


def test_signal_share_recovers_a_known_es_direction(es_signal):
    gen = torch.Generator().manual_seed(0)
    n, dim = 400, 50
    success = _outcomes(n, 0.5, gen)
    J = success.double() * 2 - 1
    v = torch.zeros(dim, dtype=torch.float64)
    v[0] = 1.0
    # h_i = J_i v + noise: E[J h] = v, E[|J h|^2] = |v|^2 + dim * 0.5^2 -> rho = 1 / 13.5
    grads = J[:, None] * v + 0.5 * torch.randn(n, dim, generator=gen, dtype=torch.float64)
    rows = es_signal.analyse(grads @ grads.T, success, None, omega=10, reps=200, seed=0)
    real = rows["real J"]
    assert real["rho"] == pytest.approx(1 / 13.5, rel=0.25)
    assert real["rho_ci"][0] < 1 / 13.5 < real["rho_ci"][1]
    assert real["p_value"] < 0.01 and real["rho"] > real["rho_null_95"]
    # two independent updates each make cos_pred with E[J h]: with each other about cos_pred^2
    assert real["cos10"] == pytest.approx(real["cos_pred"] ** 2, abs=0.1)
    assert real["cos10"] > 0.3 and abs(real["cos10_blind"]) < 0.1


def test_outcome_blind_mean_is_told_apart_from_es_signal(es_signal):
    gen = torch.Generator().manual_seed(1)
    n, dim = 400, 50
    success = _outcomes(n, 0.8, gen)
    u = torch.zeros(dim, dtype=torch.float64)
    u[3] = 1.0
    # h_i = u + noise, whatever the outcome (the clipping pull): real J "sees" mean(J) * u, but so
    # does any shuffle of the same J, and centering J removes it
    grads = u + 0.5 * torch.randn(n, dim, generator=gen, dtype=torch.float64)
    rows = es_signal.analyse(grads @ grads.T, success, None, omega=10, reps=200, seed=1)
    # E[J h] = mean(J) u = 0.6 u, E[|J h|^2] = 1 + 50 * 0.25: rho = 0.36 / 13.5
    assert rows["real J"]["rho"] == pytest.approx(0.36 / 13.5, rel=0.3)
    assert rows["real J"]["p_value"] > 0.05  # no more than the shuffled J's
    assert abs(rows["centered J"]["rho"]) < 0.01
    # outcome-blind updates agree with each other as much as the real ones
    assert rows["real J"]["cos10_blind"] == pytest.approx(rows["real J"]["cos_pred"] ** 2, abs=0.1)
    assert rows["real J"]["cos10_blind"] > 0.1


def test_mirrored_pairs_are_the_units(es_signal):
    gen = torch.Generator().manual_seed(3)
    pairs, dim = 300, 40
    d = torch.zeros(dim, dtype=torch.float64)
    d[0] = 1.0
    eps = torch.randn(pairs, dim, generator=gen, dtype=torch.float64)
    # antithetic pairs: h = +eps / -eps, the outcome follows eps . d (with noise)
    grads = torch.stack([eps, -eps], 1).reshape(2 * pairs, dim)
    score = eps @ d
    success = torch.stack([score + 0.5 * torch.randn(pairs, generator=gen) > 0,
                           -score + 0.5 * torch.randn(pairs, generator=gen) > 0], 1).reshape(-1)
    groups = torch.arange(2 * pairs) // 2
    rows = es_signal.analyse(grads @ grads.T, success, groups, omega=10, reps=200, seed=3)
    real = rows["real J"]
    assert real["unit_size"] == 2 and real["p_value"] < 0.01 and real["rho"] > 0.005
    # the pair's sum (J_a - J_b) eps is the antithetic estimate: its signal share counts per pair
    assert real["cos_pred"] == pytest.approx(es_signal.predicted_cosine(real["rho"], 5))
    blind = es_signal.analyse(grads @ grads.T, success[torch.randperm(2 * pairs, generator=gen)], groups,
                              omega=10, reps=200, seed=3)["real J"]
    assert blind["p_value"] > 0.01 and blind["rho"] < real["rho_ci"][0]


def test_success_only_feedback_weights_failures_zero(es_signal):
    """With oes.feedback=success_only the update is Σ_{successes} h: a failure's h cannot add signal."""
    gen = torch.Generator().manual_seed(4)
    n, dim = 400, 30
    grads = torch.randn(n, dim, generator=gen, dtype=torch.float64)
    success = torch.rand(n, generator=gen) < 0.5
    grads[~success] += 5.0  # failures share a direction; successes do not
    gram = grads @ grads.T
    aware = es_signal.analyse(gram, success, None, omega=10, reps=50, seed=0)["real J"]
    only = es_signal.analyse(gram, success, None, omega=10, reps=50, seed=0, feedback="success_only")["real J"]
    assert aware["rho"] > 0.3  # -h of the failures: one common direction
    assert only["rho"] < 0.05  # J = 0 on them: only the successes' (directionless) h are left


def test_predicted_cosine_and_the_omega_it_needs_agree(es_signal):
    for rho in (1e-4, 0.01, 0.2):
        omega = es_signal.omega_for_cosine(rho, 0.5)
        assert es_signal.predicted_cosine(rho, omega) == pytest.approx(0.5)
        assert es_signal.predicted_cosine(rho, 10 * omega) > 0.5
    assert math.isinf(es_signal.omega_for_cosine(0.0)) and es_signal.predicted_cosine(-0.1, 10) == 0.0


def test_mirrored_subsets_take_whole_pairs(es_signal):
    gen = torch.Generator().manual_seed(2)
    n, dim = 200, 20
    groups = torch.arange(n) // 2
    # a pair's two gradients cancel exactly: whole-pair subsets then sum to 0 for equal J
    half = torch.randn(n // 2, dim, generator=gen, dtype=torch.float64)
    grads = torch.stack([half, -half], 1).reshape(n, dim)
    J = torch.ones(n, dtype=torch.float64)
    gram = grads @ grads.T
    cos = es_signal.subset_cosine(gram, J, 10, 20, gen, groups)
    assert math.isnan(cos) or abs(cos) < 1e-6  # zero vectors: no direction at all
    assert math.isnan(es_signal.subset_cosine(gram, J, 400, 5, gen, groups))  # too few pairs


def test_tiny_run_measures_both_targets_and_mirrored_pairs(tmp_path, es_signal):
    result = es_signal.main([
        "--trajectories", "8", "--omega", "2", "--reps", "20", "--out", str(tmp_path / "out"),
        "--setting", "iid", "--setting", "mirrored", "oes.mirrored=true",
        "--sft", *sft_overrides(tmp_path),
    ])
    assert set(result["results"]) == {"iid", "mirrored"}
    for res in result["results"].values():
        assert res["n"] == 8 and set(res["targets"]) == {"executed", "perturbed"}
        for target in ("executed", "perturbed"):
            assert res["drift_max"][target] < 1e-4  # frozen policy: regenerated chunk == executed
            assert set(res["targets"][target]) == {"real J", "centered J"}
    mirrored = result["results"]["mirrored"]
    assert mirrored["pairs"] == 4 and 0 <= mirrored["discordant_pairs"] <= 4
    assert len(result["table"].splitlines()) == 1 + 2 * 2 * 2
    assert Path(result["plot"]).is_file() and (tmp_path / "out" / "results.json").is_file()
    grams = torch.load(tmp_path / "out" / "grams.pt", weights_only=False)
    assert grams["iid"]["executed"].shape == (8, 8) and grams["mirrored"]["groups"].tolist() == [0, 0, 1, 1, 2, 2, 3, 3]


def test_the_es_baseline_setting_is_refused_before_any_work(tmp_path, es_signal, capsys):
    with pytest.raises(ValueError, match="would zero every per-trajectory gradient"):
        es_signal.main(["--trajectories", "4", "--omega", "2", "--out", str(tmp_path / "out"),
                        "--setting", "centered", "oes.feedback_baseline=mean",
                        "--sft", f"demos.cache_dir={tmp_path / 'demos'}", f"cache.dir={tmp_path / 'sft'}"])
    assert not (tmp_path / "demos").exists()
    common = ["--trajectories", "4", "--omega", "2", "--out", str(tmp_path / "out"),
              "--sft", f"demos.cache_dir={tmp_path / 'demos'}", f"cache.dir={tmp_path / 'sft'}"]
    # a control would not be applied (real outcomes only), and two settings of one name would merge
    with pytest.raises(ValueError, match="oes.control='random_outcome' is not applied here"):
        es_signal.main([*common, "--setting", "ctl", "oes.control=random_outcome"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        es_signal.main([*common, "--setting", "a", "oes.sigma=0.02", "--setting", "a", "oes.sigma=0.05"])
    assert exit_info.value.code == 2  # argparse's usage error
    assert "--setting: each setting needs its own name, got ['a', 'a']" in capsys.readouterr().err
    assert not (tmp_path / "demos").exists()


def test_base_checkpoint_is_the_measured_policy_and_targets_are_chosen(tmp_path, es_signal):
    sft = ["--sft", *sft_overrides(tmp_path)]
    first = es_signal.main(["--trajectories", "4", "--omega", "2", "--reps", "10", "--targets", "executed",
                            "--setting", "sft", "--out", str(tmp_path / "a"), *sft])["results"]["sft"]
    assert set(first["targets"]) == {"executed"}
    ckpt = tmp_path / "given.pt"  # the SFT policy under another name: the file given is the one loaded
    shutil.copy(first["policy"], ckpt)
    second = es_signal.main(["--trajectories", "4", "--omega", "2", "--reps", "10", "--targets", "perturbed",
                             "--setting", "given", "--out", str(tmp_path / "b"), "--oes", f"base_checkpoint={ckpt}", *sft])
    res = second["results"]["given"]
    assert res["policy"] == str(ckpt) and set(res["targets"]) == {"perturbed"}
    assert res["drift_max"]["perturbed"] < 1e-4  # the loss regenerated with the policy that collected
    assert not (tmp_path / "b" / "sft").exists()  # no SFT step when a policy is given
    grams = torch.load(tmp_path / "b" / "grams.pt", weights_only=False)
    assert set(grams["given"]) == {"success", "groups", "perturbed"}
    # both runs in one table and plot, without collecting
    both = es_signal.main(["--omega", "2", "--from-results", str(tmp_path / "a" / "results.json"),
                           str(tmp_path / "b" / "results.json"), "--out", str(tmp_path / "ab")])
    rows = both["table"].splitlines()[1:]
    assert [r.split()[:2] for r in rows] == [["sft", "executed"]] * 2 + [["given", "perturbed"]] * 2
    assert (tmp_path / "ab" / "es_signal.png").is_file()
    with pytest.raises(ValueError, match="appears in more than one"):
        es_signal.main(["--omega", "2", "--from-results", str(tmp_path / "a" / "results.json"),
                        str(tmp_path / "a" / "results.json"), "--out", str(tmp_path / "aa")])
    with pytest.raises(ValueError, match="--omega 2, not 10"):
        es_signal.main(["--from-results", str(tmp_path / "a" / "results.json"), "--out", str(tmp_path / "a10")])
