"""``mjx-ballcup sweep`` end to end at the CLI test's tiny sizes: the study's table against an independent
computation from its per-seed rows, a rerun that adds a level measures only that level, the report regenerated
from the store alone, other sizes refused."""

import json

import numpy as np
import pytest
from scipy import stats as sps
from test_cli import TINY
from test_stats import _exact_two_sided

from mjx_ballcup import cli, seeds, stats, study, study_values
from mjx_ballcup import config as config_lib
from mjx_ballcup import store as store_lib
from mjx_ballcup.store import Store

# one worker runs the pipeline files in order, so phase (a) reuses the program the CLI test compiled
pytestmark = pytest.mark.xdist_group("pipeline")

GRID = ["--grid", "phase_b.strategy.sigma=0.5,1"]


def levels_flag(levels):
    i = TINY.index("--evaluation.noise-scales")
    return TINY[:i] + ["--evaluation.noise-scales", *map(str, levels)] + TINY[i + 3:]


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "sigma"
    assert cli.main(["sweep", "--out", str(out)] + GRID + TINY) == 0
    return out


def read_rows(out):
    return Store.read(str(out)).rows()


def test_the_table_recomputes_from_the_per_seed_rows(swept):
    table = json.loads((swept / "table.json").read_text())
    rows = read_rows(swept)
    learned = [r for r in rows if r["kind"] == "eval" and r["coupling"] == "learned"]
    assert {(r["value"], r["seed"], r["level"]) for r in learned} == {(v, s, lvl) for v in (0, 1) for s in (0, 1)
                                                                      for lvl in (1.0, 2.0)}
    for r in learned:  # each row: the successes of its starts, with scipy's Wilson interval
        assert r["num"] == 4 and r["test_seed"] == seeds.TEST_SEED and r["success_rate"] == r["successes"] / 4
        ci = sps.binomtest(r["successes"], 4).proportion_ci(method="wilson")
        assert r["ci95"] == pytest.approx([ci.low, ci.high], abs=1e-12)
    assert [v["label"] for v in table["values"]] == ["phase_b.strategy.sigma=x0.5", "phase_b.strategy.sigma=x1"]
    ps = []
    for lvl in (1.0, 2.0):
        rates = {v: np.array([r["success_rate"] for r in sorted(learned, key=lambda r: r["seed"])
                              if r["value"] == v and r["level"] == lvl]) for v in (0, 1)}
        for v in (0, 1):
            cell = next(c for c in table["cells"] if c["level"] == lvl and c["value"] == v)
            x = rates[v]
            assert cell["per_seed"] == x.tolist()
            assert (cell["median"], cell["min"], cell["max"]) == (np.median(x), x.min(), x.max())
            assert cell["iqm"] == pytest.approx(sps.trim_mean(x, 0.25), abs=1e-15)
            draws = np.random.default_rng(0).integers(0, 2, size=(stats.BOOTSTRAP_REPS, 2, 1))[:, :, 0]
            boot = [sps.trim_mean(x[d], 0.25) for d in draws]
            assert cell["iqm_ci95"] == pytest.approx(np.percentile(boot, [2.5, 97.5]).tolist(), abs=1e-15)
        comp = next(c for c in table["comparisons"] if c["level"] == lvl)
        assert comp["value"] == 1 and comp["against"] == 0
        u = sps.mannwhitneyu(rates[1], rates[0]).statistic
        assert comp["prob_improvement"] == pytest.approx(u / 4)
        assert comp["permutation_p"] == pytest.approx(_exact_two_sided(rates[1], rates[0]), abs=1e-12)
        ps.append(comp["permutation_p"])
    lo, hi = sorted(ps)  # Holm over the two comparisons, by hand
    holm = {lo: min(1, 2 * lo), hi: min(1, max(2 * lo, hi))}
    assert [c["holm_p"] for c in table["comparisons"]] == pytest.approx([holm[p] for p in ps])
    md = (swept / "report.md").read_text()
    assert "IQM [95 % CI]" in md and "Holm p" in md and "/" + "work" not in md
    for name in ("curves.png", "robustness.png"):
        assert (swept / name).stat().st_size > 10_000


def test_a_rerun_with_one_more_level_measures_only_that_level(swept, capsys, tmp_path):
    before = (swept / "rows.jsonl").read_text()
    capsys.readouterr()
    assert cli.main(["sweep", "--out", str(swept)] + GRID + levels_flag([1, 2, 3])) == 0
    out = capsys.readouterr().out
    assert out.count("finished earlier, skipped") == 2  # phase (a) and the one phase (b) program
    measured = [line for line in out.splitlines() if "success % per seed" in line]
    assert measured and all("noise x3" in line for line in measured)
    after = (swept / "rows.jsonl").read_text()
    assert after.startswith(before)
    new = [json.loads(x) for x in after[len(before):].splitlines()]
    assert {r["level"] for r in new} == {3.0} and {r["kind"] for r in new} == {"eval"}
    table = json.loads((swept / "table.json").read_text())
    assert table["levels"] == [1.0, 2.0, 3.0] and len(table["comparisons"]) == 3
    # the report is the store's: regenerated from the rows alone, the same files
    md, tj = (swept / "report.md").read_text(), (swept / "table.json").read_text()
    (swept / "report.md").unlink()
    assert cli.main(["report", str(swept)]) == 0
    assert (swept / "report.md").read_text() == md and (swept / "table.json").read_text() == tj
    # without its run folders (not evidence) a study whose rows are all stored learns nothing again
    import shutil

    shutil.move(swept / "runs", tmp_path / "runs")
    capsys.readouterr()
    assert cli.main(["sweep", "--out", str(swept)] + GRID + levels_flag([1, 2, 3])) == 0
    out = capsys.readouterr().out
    assert "phase (a), group 0: every row is stored" in out and "every row of values [0, 1] is stored" in out
    assert "compiling" not in out and "success % per seed" not in out and not (swept / "runs").exists()
    assert (swept / "rows.jsonl").read_text() == after
    shutil.move(tmp_path / "runs", swept / "runs")


@pytest.mark.slow  # a phase (b) program more, and a fresh study to compare it with: the long set
def test_a_value_appended_later_runs_alone_and_as_in_a_study_of_its_own(swept, capsys, tmp_path):
    import shutil

    out, alone = tmp_path / "sigma", tmp_path / "alone"
    shutil.copytree(swept, out)
    before = read_rows(out)
    capsys.readouterr()
    assert cli.main(["sweep", "--out", str(out), "--grid", "phase_b.strategy.sigma=0.5,1,2"] + TINY) == 0
    log = capsys.readouterr().out
    assert "program 0.0: values [2] x 2 seed(s)" in log and "values [0, 1]" not in log.split("phase (a)")[-1]
    etas = [line for line in log.splitlines() if "evaluations left about" in line]
    assert etas and etas[-1].endswith("evaluations left about 0 s)")  # the stored values' rows are not in the ETA
    after = read_rows(out)
    assert after[:len(before)] == before and {r["value"] for r in after[len(before):]} == {2}
    assert study.policy(str(out), 2, 0).startswith(str(out / "runs" / "b0_0_2"))
    assert study.policy(str(out), 0, 0).startswith(str(out / "runs" / "b0_0" / ""))
    assert cli.main(["sweep", "--out", str(alone), "--grid", "phase_b.strategy.sigma=2"] + TINY) == 0
    mine = {(r["kind"], r["seed"], r["coupling"], r["level"], r["iteration"]): r.get("success_rate")
            for r in after if r["value"] == 2}
    theirs = {(r["kind"], r["seed"], r["coupling"], r["level"], r["iteration"]): r.get("success_rate")
              for r in read_rows(alone) if r["value"] == 0 and r["phase"] == "b"}
    assert mine == theirs  # the same numbers as the value run in a study of its own
    capsys.readouterr()
    assert cli.main(["sweep", "--out", str(out), "--grid", "phase_b.strategy.sigma=1,2"] + TINY) == 2
    assert "values" in capsys.readouterr().err  # the list may grow, not change


def test_other_sizes_and_bad_grids_are_refused_in_one_line(swept, capsys):
    capsys.readouterr()
    i = TINY.index("--evaluation.num")
    other = TINY[:i + 1] + ["8"] + TINY[i + 2:]
    for argv, message in [(["--out", str(swept)] + GRID + other, "evaluation.num = 4; this run asks for 8"),
                          (["--out", str(swept), "--grid", "phase_b.no_such=1"] + TINY, "unknown setting"),
                          (["--out", str(swept), "--grid", "seed=1,2"] + TINY, "not a setting a sweep varies"),
                          (["--out", str(swept), "--grid", "phase_b.samples=2,x"] + TINY, "expected a whole number")]:
        assert cli.main(["sweep"] + argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err


def test_grid_values_their_labels_and_programs():
    cfg = config_lib.default_config()
    vals = study_values.values_of(cfg, {"phase_b.strategy.sigma": ["0.5", "0:100:5"], "phase_b.samples": [8, 16]})
    assert [v.label for v in vals] == ["phase_b.strategy.sigma=x0.5, phase_b.samples=8",
                                       "phase_b.strategy.sigma=x0.5, phase_b.samples=16",
                                       "phase_b.strategy.sigma=0:100:5, phase_b.samples=8",
                                       "phase_b.strategy.sigma=0:100:5, phase_b.samples=16"]
    assert vals[0].config.phase_b.strategy.sigma == (0.0, 150.0, 7.5)  # x0.5 of the base (0, 300, 15)
    assert vals[3].config.phase_b.samples == 16
    keys = [study._program_key(v.config) for v in vals]  # sigma is traced: one program per sample count
    assert keys[0] == keys[2] and keys[1] == keys[3] and keys[0] != keys[1]
    assert len({study._phase_a_key(v.config) for v in vals}) == 1  # phase (a) once for all
    with pytest.raises(config_lib.ConfigError, match="same config"):
        study_values.values_of(cfg, {"phase_b.samples": [60, 60]})


def test_from_a_start_values_may_differ_in_the_tasks_conditions_but_not_in_a_phase_a_setting():
    """A study of conditions (the values differ in the task's perception or uncertain model) runs phase (b) from a
    start policy; values differing in what phase (a) alone uses are refused there (phase (a) does not run)."""
    cfg = config_lib.default_config()
    conds = study_values.values_from(cfg, {"late": {"task.latency": 0.02}, "string": {"task.string_length_std": 0.005},
                                           "cup": {"task.cup_radius_std": 0.001}})
    study._check(cfg, conds, "reproduce_a_hand", "both", ())
    assert len({study._program_key(v.config) for v in conds}) == 3  # each its own program
    other = study_values.values_from(cfg, {"a": {"phase_a.iterations": 10}, "b": {"phase_a.iterations": 20}})
    with pytest.raises(config_lib.ConfigError, match="phase \\(a\\) is not run"):
        study._check(cfg, other, "reproduce_a_hand", "both", ())


def test_a_program_killed_mid_sweep_continues_from_its_checkpoint_to_the_same_numbers(tmp_path, capsys):
    import shutil

    out = tmp_path / "whole"
    assert cli.main(["sweep", "--out", str(out), "--checkpoint-every", "1"] + GRID + TINY) == 0
    cut = tmp_path / "cut"
    shutil.copytree(out, cut)
    prog = cut / "runs" / "b0_0"
    shutil.rmtree(prog / "phase_b" / "checkpoints" / "2")  # as if killed after iteration 1 of phase (b)
    for p in (prog / "phase_b").glob("policy_*.npz"):
        p.unlink()
    status = json.loads((prog / "status.json").read_text())
    (prog / "status.json").write_text(json.dumps(status | dict(state="running")))
    header, *rows = (cut / "rows.jsonl").read_text().splitlines()
    kept = [x for x in rows if json.loads(x)["kind"] == "curve" and json.loads(x)["phase"] == "a"]
    (cut / "rows.jsonl").write_text("\n".join([header, *kept]) + "\n")  # only phase (a)'s rows had been stored
    capsys.readouterr()
    assert cli.main(["sweep", "--out", str(cut), "--checkpoint-every", "1"] + GRID + TINY) == 0
    log = capsys.readouterr().out
    assert "continues from its last checkpoint" in log and "resumed from iteration 1" in log
    for p in sorted((out / "runs" / "b0_0" / "phase_b").glob("policy_*.npz")):
        assert (prog / "phase_b" / p.name).read_bytes() == p.read_bytes(), p.name
    assert (cut / "table.json").read_text() == (out / "table.json").read_text()


@pytest.mark.slow  # in the long set: the README's test command stays within 5 minutes
def test_the_committed_studies_reports_are_their_stores(tmp_path):
    """Every study folder under results/ with a store: report.md and table.json regenerate from its rows alone
    (a copy without its run folders), byte for byte."""
    import os
    import shutil

    from mjx_ballcup import conditions, report, rl_study

    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results")
    studies = sorted(os.path.relpath(d, root) for d, sub, files in os.walk(root)
                     if store_lib.exists(d) and "runs" not in d.split(os.sep))
    assert {"sweep_sigma", "paper_protocol/a", "paper_protocol/b", "perception", "ppo_tune"} <= set(studies), studies
    for d in studies:
        copy = tmp_path / d
        shutil.copytree(os.path.join(root, d), copy, ignore=shutil.ignore_patterns("runs"))
        # the numbers (the figures are drawn from them), by the study's own kind
        write = (conditions.write if conditions.is_conditions(str(copy)) else
                 rl_study.write_report if rl_study.is_rl_study(str(copy)) else report.write)
        write(str(copy), log=None, figures=False)
        for name in ("report.md", "table.json"):  # a selection's tune study keeps its store only in git
            if os.path.exists(os.path.join(root, d, name)):
                assert (copy / name).read_bytes() == open(os.path.join(root, d, name), "rb").read(), (d, name)
    # a tune-then-test folder: its choice and its report.md regenerate from its studies' stores too
    from mjx_ballcup import selection

    for d in sorted(x for x in os.listdir(root) if selection.is_selection(os.path.join(root, x))):
        copy = tmp_path / "selections" / d
        shutil.copytree(os.path.join(root, d), copy, ignore=shutil.ignore_patterns("runs"))
        selection.write_report(str(copy), log=None, figures=False)
        for name in ("report.md", "choice.json"):
            assert (copy / name).read_bytes() == open(os.path.join(root, d, name), "rb").read(), (d, name)
