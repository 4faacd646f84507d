"""The study engine's other shapes at tiny sizes: named values, phase (b) from a given policy, a held-out learning
curve at points (the same numbers as one run to the end), and phase (a) studies with their trials-to-success table,
each checked against an independent computation from the rows."""

import json

import numpy as np
import pytest
from test_sweep import read_rows

from mjx_ballcup import cli, evaluation, phase_run, policyfile, stats
from mjx_ballcup import config as config_lib

pytestmark = pytest.mark.xdist_group("pipeline")

START = ["--preset", "paper", "--start", "reproduce_a_hand", "--seeds", "2", "--phase-b.iterations", "2",
         "--phase-b.eval-conditions", "0", "--evaluation.num", "4", "--evaluation.noise-scales", "1",
         "--evaluation.couplings", "tuned_pd", "learned"]
VALUES = ["--value", "paper", "--value", "zero", "primitive.coupling_init=zero", "phase_b.strategy.sigma=0:300:15"]


@pytest.fixture(scope="module")
def curve(tmp_path_factory):
    root = tmp_path_factory.mktemp("points")
    assert cli.main(["sweep", "--out", str(root / "points"), "--points", "1"] + VALUES + START) == 0
    assert cli.main(["sweep", "--out", str(root / "plain"), "--value", "paper"] + START) == 0
    return root


def test_points_give_the_numbers_of_one_run_to_the_end(curve):
    final = lambda out: {(r["seed"], r["level"]): (r["successes"], r["mean_return"])  # noqa: E731
                         for r in read_rows(out) if r["kind"] == "eval" and r["coupling"] == "learned"
                         and r["value"] == 0 and r["iteration"] is None}
    assert final(curve / "points") == final(curve / "plain") and len(final(curve / "plain")) == 2
    for s in (0, 1):
        path = lambda study: phase_run.policy_path(str(curve / study / "runs" / "b0_0" / "phase_b"), s, 0)  # noqa
        a, b = policyfile.load_policy(path("points"))[1], policyfile.load_policy(path("plain"))[1]
        for x, y in zip(a.weights, b.weights, strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_the_heldout_curve_recomputes_from_the_rows(curve):
    out = curve / "points"
    t = json.loads((out / "table.json").read_text())
    rows = read_rows(out)
    assert t["points"] == [1] and t["start"]["policy"] == "reproduce_a_hand" and len(t["start"]["sha256"]) == 16
    ref = {r["value"]: r for r in rows if r["kind"] == "eval" and r["coupling"] == "tuned_pd"}
    assert set(ref) == {0, 1} and ref[0]["success_rate"] == ref[1]["success_rate"]  # one start policy
    got = {(h["value"], h["iteration"]): h for h in t["heldout"]}
    assert set(got) == {(v, i) for v in (0, 1) for i in (1, None)}
    for (v, it), h in got.items():
        x = np.array([r["success_rate"] for r in sorted((r for r in rows if r["kind"] == "eval" and r["coupling"]
                                                         == "learned"), key=lambda r: r["seed"])
                      if r["value"] == v and r["iteration"] == it])
        assert h["per_seed"] == x.tolist() and h["median"] == np.median(x)
        assert h["trials"] == (1 if it == 1 else 2) * 4  # 4 trials per iteration, the end at 2 iterations
        assert h["matching"] == {"tuned_pd": int(np.sum(x >= ref[v]["ci95"][0]))}
    for m in t["first_match"]:  # per seed: the first point at or above the tuned PD's lower bound
        lo = ref[m["value"]]["ci95"][0]
        want = [next((h["trials"] for h in (got[(m["value"], 1)], got[(m["value"], None)])
                      if h["per_seed"][s] >= lo), None) for s in (0, 1)]
        assert m["trials"] == want
    md = (out / "report.md").read_text()
    assert "Held-out success during learning" in md and "seeds matching tuned PD" in md and "reproduce_a_hand" in md
    assert (out / "heldout.png").stat().st_size > 10_000


def test_the_tuned_pd_reference_is_the_shipped_tuned_pd_on_the_same_starts(curve):
    """The study's tuned_pd rows (config.TUNED_PD on the start policy's w) against the shipped robust_tuned_pd
    policy evaluated on its own on the same test starts."""
    coupled, params, _ = policyfile.load_policy("robust_tuned_pd")
    env = __import__("mjx_ballcup.build", fromlist=["x"]).load_env(config_lib.paper_config())
    rows = evaluation.success_by_level(env, coupled, config_lib.Config().rollout, [params], [1.0], 4,
                                       config_lib.EvaluationConfig().seed)
    study_row = next(r for r in read_rows(curve / "points") if r["coupling"] == "tuned_pd")
    assert (rows[0]["successes"], rows[0]["n"]) == (study_row["successes"], study_row["num"])


def test_a_phase_a_study_tables_trials_to_first_and_consistent_success(tmp_path):
    out = tmp_path / "a"
    argv = ["sweep", "--out", str(out), "--preset", "paper", "--phases", "a", "--seeds", "2",
            "--phase-a.iterations", "3", "--value", "near", "task.demonstration=demonstration",
            "--value", "far", "task.demonstration=demonstration_far"]
    assert cli.main(argv) == 0
    t = json.loads((out / "table.json").read_text())
    rows = [r for r in read_rows(out) if r["kind"] == "curve"]
    assert {r["phase"] for r in rows} == {"a"} and not t["cells"] and len(t["phase_a"]) == 2
    for a in t["phase_a"]:
        assert a["values"] == [a["group"]] and a["trials"] == 3
        for i, s in enumerate((0, 1)):
            ok = [r["mean_policy_success"] >= 1 for r in sorted(rows, key=lambda r: r["iteration"])
                  if r["group"] == a["group"] and r["seed"] == s]
            first = next((k + 1 for k, x in enumerate(ok) if x), None)  # a plain loop, not stats'
            last_fail = max((k + 1 for k, x in enumerate(ok) if not x), default=0)
            consistent = None if not ok[-1] else last_fail + 1
            assert (a["first"][i], a["consistent"][i]) == (first, consistent)
            assert (first, consistent) == stats.first_and_consistent([float(x) for x in ok])
    im = {r["group"]: r for r in read_rows(out) if r["kind"] == "imitation"}  # what phase (a) starts from
    assert [im[g]["demonstration"] for g in (0, 1)] == ["demonstration.npz", "demonstration_far.npz"]
    assert im[1]["teacher_miss_m"] > 0.15 > 0.1 > im[0]["teacher_miss_m"] > 0  # a clear and a near miss
    assert not im[0]["success"] and not im[1]["success"] and im[1]["imitation_miss_m"] > 0.15
    md = (out / "report.md").read_text()
    assert "Phase (a): trials to a nominal success" in md and "`far`" in md and "robustness.png" not in md
    assert not (out / "robustness.png").exists() and (out / "curves.png").exists()


def test_the_median_trials_count_a_seed_never_there_as_beyond_the_budget():
    """A seed that never got there lies above every other: the median is still the middle seed's while fewer than
    half never got there, and not within the budget from half on."""
    from mjx_ballcup.report import _median_of

    assert _median_of([32, 48, None]) == 48.0 and _median_of([10, None, 20, 30]) == 25.0
    assert _median_of([24, 24, 24, 32, 32, 32, 48, 48, 48, None]) == 32.0
    assert _median_of([None, None, 10, 20]) is None and _median_of([None]) is None and _median_of([5, 7]) == 6.0


def test_phase_a_groups_are_compared_with_the_first_on_trials_to_consistent_success():
    """By hand: a seed never consistent counts one iteration beyond the budget (40 of a 30-trial budget); group 1
    gets there sooner than group 0 in 2 of the 9 seed pairs (a win, and two ties counted half)."""
    from mjx_ballcup import stats
    from mjx_ballcup.report import _phase_a_comparisons

    g = lambda i, c: dict(group=i, trials=30, trials_per_iteration=10, consistent=c)  # noqa: E731
    c1, c2 = _phase_a_comparisons([g(0, [10, 20, None]), g(1, [30, None, None]), g(2, [10, 20, None])])
    assert c1["against"] == 0 and c1["prob_improvement"] == pytest.approx(2 / 9)
    assert c1["permutation_p"] == pytest.approx(stats.permutation_p([30, 40, 40], [10, 20, 40]))
    assert c2["prob_improvement"] == 0.5 and c2["permutation_p"] == 1.0
    assert [c1["holm_p"], c2["holm_p"]] == stats.holm([c1["permutation_p"], c2["permutation_p"]])


@pytest.mark.parametrize("extra, message", [
    (["--points", "2"] + VALUES, "each must be below value 0's phase_b.iterations (2)"),
    (["--phases", "a"] + VALUES, "a study from a start policy runs phase (b)"),
    (["--grid", "phase_b.samples=2,3"] + VALUES, "one of the two"),
    (["--value", "x", "phase_b.no_such=1"], "unknown setting"),
    (["--value", "x", "phase_a.iterations=3", "--value", "y"], "phase (a) is not run"),
    (["--value", "x", "phase_b.samples"], "expected FIELD=V"),
])
def test_bad_studies_are_refused_in_one_line(tmp_path, capsys, extra, message):
    capsys.readouterr()
    assert cli.main(["sweep", "--out", str(tmp_path / "bad")] + START + extra) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_an_unknown_start_policy_is_named(tmp_path, capsys):
    capsys.readouterr()
    argv = ["sweep", "--out", str(tmp_path / "bad")] + START + ["--value", "x"]
    argv[argv.index("reproduce_a_hand")] = "no_such_policy"
    assert cli.main(argv) == 2
    assert "no_such_policy" in capsys.readouterr().err


def test_a_study_from_a_start_policy_may_give_its_coupling_more_kernels(tmp_path):
    out = tmp_path / "kernels"
    assert cli.main(["sweep", "--out", str(out), "--value", "m11", "--value", "m22",
                     "primitive.num_coupling_kernels=22"] + START) == 0
    rows = [r for r in read_rows(out) if r["kind"] == "eval"]
    assert {(r["group"], r["value"], r["coupling"]) for r in rows} == {
        (0, 0, "tuned_pd"), (0, 0, "learned"), (1, 1, "tuned_pd"), (1, 1, "learned")}
    coupled, params, _ = policyfile.load_policy(phase_run.policy_path(str(out / "runs" / "b1_0" / "phase_b"), 0, 0))
    assert coupled.num_coupling_kernels == 22 and params.weights.kappa.shape == (22, 3, 3)


def test_a_start_policy_whose_coupling_has_an_onset_is_refused_more_kernels(tmp_path, capsys):
    from mjx_ballcup import coupling

    coupled, params, _ = policyfile.load_policy(policyfile.resolve("reproduce_a_hand"))
    onset = coupling.hand_tuned(coupled, params.primitive, params.weights.w, kp=150.0, t_on=0.3)
    policyfile.save_policy(str(tmp_path / "onset.npz"), coupled, params._replace(weights=onset))
    argv = ["sweep", "--out", str(tmp_path / "bad")] + START + ["--value", "m22", "primitive.num_coupling_kernels=22"]
    argv[argv.index("reproduce_a_hand")] = str(tmp_path / "onset.npz")
    capsys.readouterr()
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "11 coupling kernels, the study 22" in err[0], err
