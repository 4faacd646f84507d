"""Tune, then test (mjx_ballcup.selection) at tiny sizes: the choice recomputed from the tune studies' rows, the
edge extension, the test study learning the chosen values with seeds no tuning run used, the report regenerated
byte for byte, and bad selections refused before anything runs."""

import json

import numpy as np
import pytest
from test_sweep import read_rows

from mjx_ballcup import cli, seeds, selection
from mjx_ballcup import config as config_lib
from mjx_ballcup.store import Store

pytestmark = pytest.mark.xdist_group("pipeline")

VALIDATION = selection.Starts(seeds.VALIDATION_SEED, 4, (1.0,))
SIGMA = "phase_b.strategy.sigma"
# the second candidate differs in a traced number: every round is one program (three compilations in all); the
# script's end-to-end test (tests/test_scripts.py, the long set) compares strategies of their own programs
CANDIDATES = {"power": selection.Candidate({}, SIGMA, (0.5, 1.0)),
              "decay": selection.Candidate({"phase_b.strategy.sigma_decay": 0.9}, SIGMA, (0.5, 1.0))}


def tiny():
    return config_lib.override(config_lib.preset("paper"), {
        "phase_b.iterations": 2, "phase_b.samples": 2, "phase_b.eval_conditions": 0, "evaluation.num": 4,
        "evaluation.noise_scales": (1.0,), "evaluation.couplings": ("tuned_pd", "learned")})


@pytest.fixture(scope="module")
def chosen(tmp_path_factory):
    out = tmp_path_factory.mktemp("selection") / "sel"
    res = selection.tune_and_test(tiny(), CANDIDATES, out=str(out), validation=VALIDATION, tune_seeds=2, seeds=2,
                                  extend_edges=1, start="reproduce_a_hand", log=lambda m: None)
    return out, res


def _scores(out):
    """{(candidate, value): median over tuning seeds of the mean validation success}, from the rows alone."""
    got = {}
    for folder in ("tune", "tune_edge1"):
        values = Store.read(str(out / folder)).fixed["values"]
        labels = {v["index"]: v["label"] for v in values}
        by = {}
        for r in read_rows(out / folder):
            if r["kind"] == "eval" and r["coupling"] == "learned":
                by.setdefault(r["value"], {}).setdefault(r["seed"], []).append(r["success_rate"])
        for i, per_seed in by.items():
            name, setting = labels[i].rsplit(" ", 1)
            got[name, float(setting.split("=")[1])] = float(np.median([np.mean(x) for x in per_seed.values()]))
    return got


def test_the_choice_recomputes_from_the_tune_rows(chosen):
    out, res = chosen
    scores = _scores(out)
    for name in CANDIDATES:
        tried = [v for (n, v) in scores if n == name]
        assert sorted(tried)[:2] == [0.25, 0.5] or sorted(tried)[-2:] == [1.0, 2.0]  # one value beyond an edge
        assert len(tried) == 3  # the grid and one extension round
        first = {0.5: 0, 1.0: 1}  # the grid's order, then the extension: the first tried wins a tie
        best = max(tried, key=lambda v: (scores[name, v], -first.get(v, 2)))
        c = res["choice"][name]
        assert c["chosen"] == best and c["at_edge"] == (best in (min(tried), max(tried)))
        assert {t["value"]: t["score"][0] for t in c["tried"]} == {v: scores[name, v] for v in tried}
    assert json.loads((out / "choice.json").read_text()) == res["choice"]


def test_the_test_learns_the_choice_with_fresh_seeds_on_test_starts(chosen):
    out, res = chosen
    study = Store.read(str(out / "test")).fixed
    tune = Store.read(str(out / "tune")).fixed
    assert study["seeds"] == [100, 101] and tune["seeds"] == [0, 1]
    assert study["test_seed"] == tiny().evaluation.seed != tune["test_seed"] == seeds.VALIDATION_SEED
    base = tiny().phase_b.strategy.sigma
    for v in study["values"]:
        want = res["choice"][v["label"]]["chosen"]
        np.testing.assert_allclose(v["changes"][SIGMA], [want * s for s in base])
    rows = [r for r in read_rows(out / "test") if r["kind"] == "eval"]
    assert {r["seed"] for r in rows if r["coupling"] == "learned"} == {100, 101}
    assert {r["test_seed"] for r in rows} == {tiny().evaluation.seed}
    assert res["test"]["comparisons"] and res["test"]["comparisons"][0]["against"] == 0  # against power


def test_the_report_regenerates_from_the_stores(chosen):
    out, _ = chosen
    before = {p: (out / p).read_bytes() for p in ("report.md", "choice.json", "test/report.md", "tune/table.json")}
    # the tune studies draw no figures (their scores are the report's table); git keeps their stores only
    assert not list(out.glob("tune*/*.png")) and (out / "test" / "curves.png").exists()
    for p in ("report.md", "tune/table.json", "tune/report.md", "tune_edge1/table.json"):
        (out / p).unlink()  # the choice is recomputed from the stores' rows, not from a derived file
    assert cli.main(["report", str(out)]) == 0
    assert {p: (out / p).read_bytes() for p in before} == before
    assert not list(out.glob("tune*/*.png"))
    text = before["report.md"].decode()
    assert "| power | sigma |" in text and "## Test" in text


@pytest.mark.slow  # compiles another round of tune programs: the long set
def test_a_rerun_with_more_extension_rounds_asks_each_round_for_what_it_holds(chosen, tmp_path):
    """Round k is chosen from the rounds before it, so a rerun allowed more rounds finds round 1 complete (not a
    store asked for another value) and adds rounds only beyond it."""
    import shutil

    out, _ = chosen
    copy = tmp_path / "sel"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("runs"))
    before = (copy / "tune_edge1" / "rows.jsonl").read_bytes()
    first = selection.choice(str(copy), CANDIDATES, before=1)  # what round 1 was chosen from: the grid alone
    assert all(t["study"] == "tune" for c in first.values() for t in c["tried"])
    res = selection.tune_and_test(tiny(), CANDIDATES, out=str(copy), validation=VALIDATION, tune_seeds=2, seeds=2,
                                  extend_edges=2, start="reproduce_a_hand", test=False, log=lambda m: None)
    assert (copy / "tune_edge1" / "rows.jsonl").read_bytes() == before
    rounds = {t["study"] for c in res["choice"].values() for t in c["tried"]}
    assert {"tune", "tune_edge1"} <= rounds <= {"tune", "tune_edge1", "tune_edge2"}


def test_beyond_the_edge_by_hand():
    t = lambda *vs: [dict(value=v, score=[s]) for v, s in vs]  # noqa: E731
    assert selection.beyond_edge(t((1.0, 0.5), (2.0, 0.7)), (1.0, 2.0)) == 4.0
    assert selection.beyond_edge(t((1.0, 0.5), (2.0, 0.4)), (1.0, 2.0)) == 0.5
    assert selection.beyond_edge(t((1.0, 0.5), (2.0, 0.7), (4.0, 0.6)), (1.0, 2.0)) is None
    assert selection.beyond_edge(t((1.0, 0.5), (2.0, 0.5)), (1.0, 2.0)) == 0.5  # a tie: the first tried


def test_phase_a_scores_order_values_that_all_miss_by_their_log_return():
    """Three values, every run missing (their returns underflow to 0 in float32): trials to consistent success and
    the final success tie, so the final log-return of the mean policy decides; an older store without it scores
    -inf there (the first value tried wins the tie, as before)."""
    g = lambda vals, logs: dict(values=vals, trials=80, trials_per_iteration=8, consistent=[None, None],  # noqa: E731
                                final_success=[0.0, 0.0], **({} if logs is None else dict(final_log_return=logs)))
    table = dict(phase_a=[g([0], [-900.0, -700.0]), g([1], [-50.0, -30.0]), g([2], [-400.0, -20.0]), g([3], None)])
    scores = selection._score(table, [], "a")
    assert scores[0] == [-88.0, 0.0, -800.0] and scores[1] == [-88.0, 0.0, -40.0] and scores[3][2] == -np.inf
    assert max(scores, key=scores.get) == 1


@pytest.mark.parametrize("kw, words", [
    (dict(tune_seeds=2, seeds=2, test_seed=1), "include tuning seeds"),
    (dict(validation=selection.Starts(config_lib.Config().evaluation.seed, 4, (1.0,))), "share seed"),
    (dict(candidates={"power": selection.Candidate({}, SIGMA, (1.0, 0.5))}), "rising"),
    (dict(candidates={"power": selection.Candidate({SIGMA: 1.0}, SIGMA, (0.5, 1.0))}), "both searched and fixed"),
    (dict(candidates={}), "at least one candidate"),
])
def test_bad_selections_are_refused(tmp_path, kw, words):
    args = dict(candidates=CANDIDATES, out=str(tmp_path / "x"), validation=VALIDATION) | kw
    with pytest.raises(config_lib.ConfigError, match=words):
        selection.tune_and_test(tiny(), args.pop("candidates"), **args)
    assert not (tmp_path / "x").exists()
