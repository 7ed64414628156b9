"""benchmarks/seed_summary.py: the per-seed table and target counts from recipe summaries."""
from __future__ import annotations

import json

import pytest
from _scripts import load_script


def _module():
    return load_script("benchmarks/seed_summary.py")


def _res(k, n):
    return {"num_success_once": k, "num_episodes": n}


def _summary(path, points, baseline=(253, 400)):
    curve = [{"update": u, "adapted": _res(k, n)} for u, (k, n) in points.items()]
    path.write_text(json.dumps({"curve": curve, "final": {"baseline": _res(*baseline)}}))
    return str(path)


def test_table_counts_runs_at_the_target_and_skips_small_points(tmp_path, capsys):
    mod = _module()
    a = _summary(tmp_path / "a.json", {2: (49, 50), 4: (380, 400), 8: (390, 400)})
    b = _summary(tmp_path / "b.json", {4: (300, 400)})  # stopped after 4
    fresh = tmp_path / "fa.json"
    fresh.write_text(json.dumps(_res(940, 1000)))
    early = tmp_path / "fa4.json"
    early.write_text(json.dumps(_res(900, 1000)))
    mod.main([f"a={a}", f"b={b}", "--fresh", f"a={fresh}", f"a@4={early}", "--target", "0.95",
              "--plot", str(tmp_path / "p.png")])
    out = capsys.readouterr().out
    assert "after 2" not in out  # n = 50 < --min-episodes
    assert "| a | 0.950 [" in out and "| b | 0.750 [" in out
    assert "after 4 updates: 1 of 2 runs at or above 0.95 (a)" in out
    assert "after 8 updates: 1 of 1 runs" in out  # b was not evaluated there
    assert "fresh evaluation after 8 updates: 0 of 1 runs" in out  # a's last update; 0.940 < 0.95
    assert "| a | 0.950 [" in out and "0.900 [" in out  # a@4 in its own column
    assert (tmp_path / "p.png").stat().st_size > 0


def test_bad_arguments_are_named(tmp_path, capsys):
    mod = _module()
    a = _summary(tmp_path / "a.json", {4: (380, 400)})
    cases = [([a], "expected NAME=PATH"),  # no NAME=
             ([f"a={a}", "--fresh", f"z={a}"], "--fresh names a run that is not given: 'z'"),
             ([f"a={a}", "--fresh", f"a@x={a}"], "'a@x': expected NAME@UPDATES with an integer"),
             ([f"a={a}", "--fresh", f"a@best={a}"], "run 'a' kept no best policy")]
    for args, message in cases:
        with pytest.raises(SystemExit):
            mod.main(args)
        assert message in capsys.readouterr().err, args
    (tmp_path / "x.json").write_text(json.dumps({"num_episodes": 3}))
    with pytest.raises(ValueError, match="not an Online-ES recipe summary"):
        mod.main([f"x={tmp_path / 'x.json'}"])


def test_online_mode_reads_each_accepted_policys_omega_and_names_the_kept_best(tmp_path, capsys):
    mod = _module()
    # train_stats row u + 1 judged the policy after u updates; the last one is final_check's
    stats = [{"update": 1, "judged_episodes": 500, "judged_successes": 300},
             {"update": 2, "judged_episodes": 420, "judged_successes": 399},
             {"update": 3, "judged_episodes": 100, "judged_successes": 99}]  # below --min-episodes
    summary = {"train_stats": stats, "updates": 3, "best": {"update": 1},
               "lr_restarts": [{"after_update": 2, "rate": 0.9, "best_update": 1, "best_rate": 0.95,
                                "lr_from": 1e-4, "lr_to": 3e-5, "restored": True}],
               "final_check": {"after_update": 3, "judged_episodes": 410, "judged_successes": 380}}
    (tmp_path / "a.json").write_text(json.dumps(summary))
    fresh = tmp_path / "f1.json"
    fresh.write_text(json.dumps(_res(960, 1000)))
    mod.main([f"a={tmp_path / 'a.json'}", "--online", "--fresh", f"a@best={fresh}",
              "--plot", str(tmp_path / "p.png")])
    out = capsys.readouterr().out
    assert "online after 0 (n = 500)" in out and "online after 1 (n = 420)" in out
    assert "online after 2" not in out  # its Omega's 100 episodes are below --min-episodes
    assert "| a | 0.600 [" in out and "0.950 [" in out and "0.927 [" in out  # 300/500, 399/420, 380/410
    assert "online after 1 updates: 1 of 1 runs at or above 0.95 (a)" in out
    assert "a: oes.keep_best kept the policy after 1 updates (online 0.950 [" in out
    assert "fresh 0.960 [" in out and "fresh eval after 1 (n = 1000)" in out  # a@best is a@1
    assert "fresh evaluation of the oes.keep_best policy: 1 of 1 runs at or above 0.95 (a)" in out
    assert ("a: oes.lr_schedule=plateau restarted after 2 updates (online 0.900; best 0.950 after 1): "
            "lr 0.0001 -> 3e-05, from the policy after 1") in out
    assert (tmp_path / "p.png").stat().st_size > 0
    (tmp_path / "c.json").write_text(json.dumps({"curve": []}))
    other = tmp_path / "f2.json"
    other.write_text(json.dumps(_res(900, 1000)))
    capsys.readouterr()
    mod.main([f"a={tmp_path / 'a.json'}", "--online", "--fresh", f"a@best={fresh}", f"a@1={fresh}"])  # the same
    assert "0.960 [" in capsys.readouterr().out  # its fresh rate, 960 / 1000, shown once for the policy
    with pytest.raises(SystemExit):  # a@best is update 1: two different evaluations of one policy
        mod.main([f"a={tmp_path / 'a.json'}", "--online", "--fresh", f"a@best={fresh}", f"a@1={other}"])
    assert "already has a different evaluation (960 / 1000, this one 900 / 1000)" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no 'train_stats'"):
        mod.main([f"c={tmp_path / 'c.json'}", "--online"])


def test_a_run_evaluated_on_too_few_episodes_is_named_and_the_fresh_baseline_shows(tmp_path, capsys):
    mod = _module()
    # s1 reached update 5 but was evaluated there on 50 episodes: its cell is "–", and the count
    # says it was not counted (it used to vanish from "1 of 1 runs")
    s0 = _summary(tmp_path / "s0.json", {5: (196, 200), 6: (390, 400)})
    s1 = _summary(tmp_path / "s1.json", {5: (20, 50), 6: (300, 400)})
    mod.main([f"s0={s0}", f"s1={s1}", "--target", "0.95"])
    out = capsys.readouterr().out
    assert ("after 5 updates: 1 of 1 runs at or above 0.95 (s0); not counted, evaluated on fewer than 200: "
            "s1 (n = 50)") in out
    assert "after 6 updates: 1 of 2 runs at or above 0.95 (s0)\n" in out  # both counted there
    # a summary without a baseline (eval.baseline=false): the fresh baseline still gets its row
    (tmp_path / "nb.json").write_text(json.dumps({"curve": [{"update": 4, "adapted": _res(380, 400)}], "final": {}}))
    fresh = tmp_path / "fb.json"
    fresh.write_text(json.dumps(_res(640, 1000)))
    last = tmp_path / "fl.json"
    last.write_text(json.dumps(_res(900, 1000)))
    mod.main([f"a={tmp_path / 'nb.json'}", "--fresh-baseline", str(fresh), "--fresh", f"a={last}"])
    out = capsys.readouterr().out
    assert "| SFT baseline (no updates; fresh n = 1000) | – | 0.640 [" in out
    # the columns' n are the runs' own, one column at a time; the SFT row names its own n
    (tmp_path / "b.json").write_text(json.dumps({"curve": [{"update": 4, "adapted": _res(150, 200)}],
                                                "final": {"baseline": _res(250, 400)}}))
    f4, f8 = tmp_path / "f4.json", tmp_path / "f8.json"
    f4.write_text(json.dumps(_res(150, 200)))
    f8.write_text(json.dumps(_res(900, 1000)))
    mod.main([f"b={tmp_path / 'b.json'}", "--fresh", f"b@4={f4}", f"b@8={f8}"])
    out = capsys.readouterr().out
    assert "fresh eval after 4 (n = 200) | fresh eval after 8 (n = 1000)" in out
    assert "| SFT baseline (no updates; n = 400) |" in out
