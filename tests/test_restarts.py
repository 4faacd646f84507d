"""Best of K restarts (mjx_ballcup.restarts): the choice against hand-made numbers, the settings refused in one line,
and a tiny study whose runs are plain runs of their seeds, its kept runs those a recomputation from the rows picks,
evaluated and returned by study.policy as they are."""

import dataclasses
import os
import re

import numpy as np
import pytest
from test_sweep import read_rows

from mjx_ballcup import cli, phase_run, policyfile, restarts, seeds, study
from mjx_ballcup import config as config_lib

pytestmark = pytest.mark.xdist_group("pipeline")

SIZES = ["--preset", "paper", "--start", "reproduce_a_hand", "--phase-b.iterations", "2", "--phase-b.eval-conditions",
         "0", "--evaluation.num", "4", "--evaluation.noise-scales", "2", "--evaluation.couplings", "learned"]


def _cfg(seeds_=2, k=3, seed=10):
    base = config_lib.default_config()
    return dataclasses.replace(base, seed=seed, seeds=seeds_, phase_b=dataclasses.replace(base.phase_b, restarts=k))


def test_the_choice_takes_the_best_success_then_the_best_return_then_the_first_restart():
    cfg = _cfg()  # run j + k * 2 is restart k of seed j
    success = [0.90, 0.50, 0.95, 0.50, 0.95, 0.40]
    mean_return = [0.50, 0.30, 0.10, 0.30, 0.20, 0.90]
    assert restarts.choose(cfg, success, mean_return) == [4, 1]  # seed 0: a tie on success, return; seed 1: first
    assert restarts.choose(cfg, [0.1, 0.2, 0.1, 0.3, 0.1, 0.2], [0.0] * 6) == [0, 3]
    with pytest.raises(ValueError, match="one success and one return per run"):
        restarts.choose(cfg, success[:4], mean_return[:4])


def test_the_runs_of_a_seed_are_plain_seeds_of_one_program():
    cfg = _cfg()
    assert restarts.run_seeds(cfg) == [[10, 12, 14], [11, 13, 15]]
    prog = restarts.program_config(cfg)
    assert (prog.seed, prog.seeds, prog.phase_b.restarts) == (10, 6, 1)
    assert prog == dataclasses.replace(cfg, seeds=6, phase_b=dataclasses.replace(cfg.phase_b, restarts=1))
    one = _cfg(k=1)
    assert restarts.program_config(one) is one and restarts.run_seeds(one) == [[10], [11]]
    assert restarts.level(cfg) == 4.0  # the main job's training noise


@pytest.mark.parametrize("changes, message", [
    ({"phase_b.restarts": 0}, "restarts must be >= 1"),
    ({"phase_b.restart_starts": 0}, "restart_starts must be >= 1"),
    ({"phase_a.restarts": 2}, "phase_a.restarts must be 1"),
    ({"phase_b.restarts": 2, "phase_b.noise_scale": (2.0, 8.0)}, "not a mixture"),
    ({"phase_b.restarts": 4, "seed": config_lib.MAX_SEED - 2}, "learning seeds seed .. seed + 3"),
])
def test_bad_restart_settings_are_refused(changes, message):
    with pytest.raises(config_lib.ConfigError, match=re.escape(message)):
        config_lib.override(config_lib.default_config(), changes)


def test_learn_refuses_restarts_in_one_line(tmp_path, capsys):
    capsys.readouterr()
    assert cli.main(["learn", "--out", str(tmp_path / "r"), "--phase-b.restarts", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "phase_b.restarts 2" in err[0] and "sweep" in err[0], err


@pytest.mark.slow
def test_a_study_keeps_the_best_run_per_seed_and_evaluates_it(tmp_path):
    best, plain = tmp_path / "best", tmp_path / "plain"
    assert cli.main(["sweep", "--out", str(best), "--seeds", "2", "--value", "best_of_2", "phase_b.restarts=2",
                     "phase_b.restart_starts=6"] + SIZES) == 0
    assert cli.main(["sweep", "--out", str(plain), "--seeds", "4", "--value", "plain"] + SIZES) == 0
    tried = [r for r in read_rows(best) if r["kind"] == "restart"]
    assert sorted((r["for_seed"], r["restart"], r["seed"]) for r in tried) == [(0, 0, 0), (0, 1, 2), (1, 0, 1),
                                                                              (1, 1, 3)]
    assert {(r["level"], r["num"], r["test_seed"]) for r in tried} == {(1.0, 6, seeds.VALIDATION_SEED)}
    kept = {}
    for s in (0, 1):  # recomputed from the rows: the best success, then the best return, then the first restart
        mine = sorted((r for r in tried if r["for_seed"] == s), key=lambda r: r["restart"])
        want = max(mine, key=lambda r: (r["success_rate"], r["mean_return"], -r["restart"]))
        assert [r["chosen"] for r in mine] == [r is want for r in mine]
        kept[s] = want["seed"]
    # every run is the plain run of its seed: the same policy bit for bit, so the kept one is evaluated as it is
    plain_eval = {r["seed"]: r for r in read_rows(plain) if r["kind"] == "eval" and r["coupling"] == "learned"}
    best_eval = {r["seed"]: r for r in read_rows(best) if r["kind"] == "eval" and r["coupling"] == "learned"}
    for s in (0, 1):
        a = policyfile.load_policy(study.policy(str(best), 0, s))[1]
        b = policyfile.load_policy(study.policy(str(plain), 0, kept[s]))[1]
        for x, y in zip(a.weights, b.weights, strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert (best_eval[s]["successes"], best_eval[s]["mean_return"]) == (
            plain_eval[kept[s]]["successes"], plain_eval[kept[s]]["mean_return"])
    report = (best / "report.md").read_text()
    assert "## Restarts" in report and "6 validation starts of seed 1000003 at x1" in report


@pytest.mark.slow
def test_values_swept_as_one_program_keep_their_own_best_runs(tmp_path):
    best, plain = tmp_path / "best", tmp_path / "plain"
    half = ["phase_b.strategy.sigma=0.5"]  # two values that differ in a traced number only: one vmapped program
    assert cli.main(["sweep", "--out", str(best), "--seeds", "2", "--value", "a", "phase_b.restarts=2",
                     "phase_b.restart_starts=6", "--value", "b", "phase_b.restarts=2", "phase_b.restart_starts=6",
                     *half] + SIZES) == 0
    assert cli.main(["sweep", "--out", str(plain), "--seeds", "4", "--value", "a", "--value", "b", *half]
                    + SIZES) == 0
    assert len(os.listdir(best / "runs")) == 1 and (best / "runs" / "b0_0" / "sweep.json").exists()
    rows = read_rows(best)
    for value in (0, 1):
        kept = {r["for_seed"]: r["seed"] for r in rows if r["kind"] == "restart" and r["value"] == value
                and r["chosen"]}
        assert set(kept) == {0, 1}
        for s in (0, 1):  # the value's kept run is the same run of the plain sweep of 2 values x 4 seeds
            a = policyfile.load_policy(study.policy(str(best), value, s))[1]
            folder = str(plain / "runs" / "b0_0" / "phase_b")  # run r of the plain sweep: value r // 4, seed r % 4
            b = policyfile.load_policy(phase_run.policy_path(folder, value * 4 + kept[s], 0, 4))[1]
            for x, y in zip(a.weights, b.weights, strict=True):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
