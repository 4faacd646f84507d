"""The README's Python example runs as written (at the tiny sizes of tests/test_cli.py, which compiled the same
programs earlier in the session), and the package's front door."""

import os
import re

import pytest

import mjx_ballcup as mb
from mjx_ballcup import config as config_lib

# one worker runs these files in order, so the README example reuses the programs the CLI test compiled
pytestmark = pytest.mark.xdist_group("pipeline")


README = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md")


def tiny_config():
    from test_cli import TINY_CHANGES  # the CLI test's sizes and options: the same compiled programs

    return config_lib.override(config_lib.default_config(), TINY_CHANGES)


def test_readme_python_example_runs_as_written(tmp_path, monkeypatch, capsys):
    text = open(README).read()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "the README has no Python example"
    code = blocks[0]
    assert len(code.strip().splitlines()) <= 15
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(mb, "default_config", tiny_config)  # tiny sizes; every line of the example runs
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "'x1':" in out and "learned" in out
    assert (tmp_path / "runs" / "example" / "phase_b" / "policy.npz").exists()


def test_front_door_names():
    for name in ("default_config", "preset", "run", "evaluate", "load_policy", "load_config", "override",
                 "setup_host_devices", "Config"):
        assert hasattr(mb, name), name
    assert mb.preset("paper") == config_lib.paper_config()
    with pytest.raises(AttributeError):
        mb.no_such_thing  # noqa: B018


def test_the_front_door_is_discoverable(capsys):
    from mjx_ballcup import cli

    names = dir(mb)
    for name in ("run", "evaluate", "sweep", "objective", "stats", "default_config", "load_policy"):
        assert name in names, name
    assert os.path.exists(os.path.join(os.path.dirname(mb.__file__), "py.typed"))
    with pytest.raises(SystemExit):
        cli.main(["--version"])
    assert capsys.readouterr().out.strip() == f"mjx-ballcup {mb.__version__}"
    with pytest.raises(SystemExit):
        cli.main(["learn", "--help"])
    text = capsys.readouterr().out
    assert "(default: None)" not in text and "CFG__" not in text  # a flag's default once, a metavar that reads
    assert "{power,cem,cmaes,snes,pibb,reinforce,enac,rwr,evosax:ALGORITHM}" in text and "{auto,mjx,c}" in text


def test_readme_test_times_are_the_last_ci_runs():
    """The README's test counts and times are results/ci/times.json's (written by .ci/run)."""
    import json

    ci = json.load(open(os.path.join(os.path.dirname(README), "results", "ci", "times.json")))
    text = " ".join(open(README).read().split())
    fast = re.search(r"\((\d+) tests in (\d+) min (\d+) s on a fresh clone", text)
    long = re.search(r"; (\d+) tests in (\d+) min; both times from", text)
    assert fast and long, "the README states no test times"
    assert (int(fast[1]), 60 * int(fast[2]) + int(fast[3])) == (ci["fast"]["passed"], ci["fast"]["seconds"])
    assert (int(long[1]), int(long[2])) == (ci["long"]["passed"], round(ci["long"]["seconds"] / 60))
    assert ci["fast"]["seconds"] <= 300, "the README's test command must finish within 5 minutes"


def test_readme_headline_table_is_the_final_studys():
    """Every cell of the README's headline table is results/robust_final/table.json's, rounded as printed."""
    import json

    def table_of(study):
        return json.load(open(os.path.join(os.path.dirname(README), "results", study, "table.json")))

    tables = {"": table_of("robust_final"), "realistic": table_of("realistic_final")}
    shipped_value = json.load(open(os.path.join(os.path.dirname(README), "results", "realistic_final",
                                                "shipped.json")))["value"]
    text = open(README).read()
    section = text[text.index("## The headline result"):]
    rows = re.findall(r"^\| (\d+)x([^|]*)\| ([\d.]+) \| ([\d.]+) \[([\d.]+), ([\d.]+)\] \| \*\*([\d.]+)\*\* "
                      r"\(([\d.]+), ([\d.]+)\) \|$", section, flags=re.M)
    assert len(rows) >= 5, "the README's headline table has no rows"
    assert sum("realistic" in r[1] for r in rows) >= 2, "the headline table lacks the realistic preset's rows"
    pct = lambda x: f"{100 * x:.1f}"  # noqa: E731
    for level, label, *cells in rows:
        realistic = "realistic" in label  # under the realistic preset: the PD retuned for it (the 'hand' rows)
        table = tables["realistic" if realistic else ""]
        value = shipped_value if realistic else 0  # the recipe whose policies ship
        ref = {r["coupling"]: r for r in table["reference"] if r["level"] == float(level) and r["value"] == value}
        (learned,) = [c for c in table["cells"] if c["level"] == float(level) and c["value"] == value]
        pd = ref["hand" if realistic else "tuned_pd"]
        assert cells == [pct(ref["none"]["success_rate"]), pct(pd["success_rate"]), *map(pct, pd["ci95"]),
                         pct(learned["median"]), pct(learned["min"]), pct(learned["max"])], (level, label)
    from mjx_ballcup import seeds

    assert tables[""]["seeds"] == list(range(100, 110)) and tables[""]["test_seed"] == seeds.TEST_SEED
    assert tables["realistic"]["seeds"] == list(range(300, 310))  # on its own fresh test seed (its script's)
    assert tables["realistic"]["test_seed"] not in (seeds.TEST_SEED, seeds.VALIDATION_SEED)


def test_the_layout_stays_within_its_limits():
    """Modules of one job, thin studies, a short README, results/ as evidence (no run folders) and no machine's
    absolute path in the tree."""
    import glob
    import subprocess

    root = os.path.dirname(README)

    def lengths(pattern):
        return {os.path.relpath(f, root): sum(1 for _ in open(f))
                for f in glob.glob(os.path.join(root, pattern), recursive=True)}

    modules, studies = lengths("mjx_ballcup/**/*.py"), lengths("experiments/*.py")
    assert modules and max(modules.values()) <= 450, {f: n for f, n in modules.items() if n > 450}
    assert studies and max(studies.values()) <= 200, {f: n for f, n in studies.items() if n > 200}
    assert sum(1 for _ in open(README)) <= 150
    assert [f for f in modules if "SystemExit" in open(os.path.join(root, f)).read()] == []  # the CLI returns 2
    if not os.path.isdir(os.path.join(root, ".git")):
        pytest.skip("not a git checkout: the tracked files are unknown")
    tracked = subprocess.run(["git", "ls-files", "results"], cwd=root, capture_output=True, text=True,
                             check=True).stdout.split()
    # a guard against run folders and dumps (results/ once held 2,293 files): each study's evidence is a handful of
    # files (report, table, figures, its store, meta.json); at most 200 in all (about 30 studies' evidence)
    assert len(tracked) <= 200, len(tracked)
    assert not [f for f in tracked if "/runs/" in f or "checkpoint" in f]
    found = subprocess.run(["git", "grep", "-l", "-E", "(/home/|/Users/|/work/|/tmp/)[A-Za-z0-9_.-]+/"],
                           cwd=root, capture_output=True, text=True).stdout.split()
    assert found == [], found


def test_each_doc_page_opens_with_a_summary_of_at_most_five_lines():
    import glob

    for f in glob.glob(os.path.join(os.path.dirname(README), "docs", "*.md")):
        title, blank, *rest = open(f).read().split("\n")
        assert title.startswith("# ") and blank == "" and rest[0], f
        first = rest[:rest.index("")] if "" in rest else rest
        assert len(first) <= 5, (f, len(first))


def test_the_seed_counts_and_margins_quoted_with_the_headline_table_are_the_studys():
    """The README's "+2.6 points at 4x, +4.5 at 5x", "every seed above it from 2x to 4x (9 of 10 at 5x, 6 of 10 at
    8x)" and docs/robustness.md's "seeds above the tuned PD" column, from results/robust_final/table.json."""
    import json

    root = os.path.dirname(README)
    table = json.load(open(os.path.join(root, "results", "robust_final", "table.json")))
    pd = {r["level"]: r["success_rate"] for r in table["reference"] if r["coupling"] == "tuned_pd"}
    above = {c["level"]: sum(x > pd[c["level"]] for x in c["per_seed"]) for c in table["cells"]}
    margin = {c["level"]: round(100 * (c["median"] - pd[c["level"]]), 1) for c in table["cells"]}
    text = " ".join(open(README).read().split())
    m = re.search(r"\(\+([\d.]+) points at the 4x training noise, \+([\d.]+) at 5x\), and every seed is above it from "
                  r"2x to 4x \((\d+) of 10 at 5x, (\d+) of 10 at 8x\)", text)
    assert m, "the README's margins and seed counts moved"
    assert (float(m[1]), float(m[2])) == (margin[4.0], margin[5.0])
    assert all(above[lv] == 10 for lv in (2.0, 2.5, 3.0, 3.5, 4.0)) and (int(m[3]), int(m[4])) == (above[5.0],
                                                                                                    above[8.0])
    doc = open(os.path.join(root, "docs", "robustness.md")).read()
    rows = re.findall(r"^\| ([\d.]+)x[^|]*\|(?:[^|]*\|){4} (\d+) \|$", doc, flags=re.M)
    assert len(rows) == len(above)
    assert {float(lv): int(k) for lv, k in rows} == above


def test_the_twice_the_noise_table_is_the_studys():
    """docs/robustness.md's table of the double-noise test: every cell from results/double_noise_final/table.json."""
    import json

    root = os.path.dirname(README)
    t = json.load(open(os.path.join(root, "results", "double_noise_final", "table.json")))
    doc = open(os.path.join(root, "docs", "robustness.md")).read()
    pct = lambda x: f"{100 * x:.1f}"  # noqa: E731
    for value, name in ((0, "tuned PD"), (2, "tuned PD on 22 coupling kernels (the same gains)")):
        pd = {r["level"]: r for r in t["reference"] if r["coupling"] == "tuned_pd" and r["value"] == value}
        row = " | ".join(f"{pct(pd[lv]['success_rate'])} [{pct(pd[lv]['ci95'][0])}, {pct(pd[lv]['ci95'][1])}]"
                         for lv in (4.0, 5.0, 6.0, 8.0))
        assert f"| {name} | {row} | |" in doc
    for value, name in ((0, "the main job's recipe"), (1, "40 iterations"), (2, "22 coupling kernels")):
        cells = {c["level"]: c for c in t["cells"] if c["value"] == value}
        got = [f"{pct(c['median'])} ({pct(c['min'])}, {pct(c['max'])})" for c in (cells[lv] for lv in (4.0, 5.0, 6.0,
                                                                                                      8.0))]
        c8 = cells[8.0]
        line = next(x for x in doc.splitlines() if x.startswith(f"| learned, {name} |"))
        assert line.replace("**", "") == (f"| learned, {name} | {' | '.join(got)} | {pct(c8['iqm'])} "
                                          f"[{pct(c8['iqm_ci95'][0])}, {pct(c8['iqm_ci95'][1])}] |"), line


def test_the_best_of_restarts_table_is_the_studys():
    """docs/robustness.md's table of the best of 4 runs per seed: every cell from
    results/double_noise_restarts/table.json (its two values and the tuned PD on the same starts)."""
    import json

    root = os.path.dirname(README)
    t = json.load(open(os.path.join(root, "results", "double_noise_restarts", "table.json")))
    doc = open(os.path.join(root, "docs", "robustness.md")).read()
    pct = lambda x: f"{100 * x:.1f}"  # noqa: E731
    lv = (4.0, 5.0, 6.0, 8.0)
    pd = {r["level"]: r for r in t["reference"] if r["coupling"] == "tuned_pd" and r["value"] == 0}
    row = " | ".join(f"{pct(pd[x]['success_rate'])} [{pct(pd[x]['ci95'][0])}, {pct(pd[x]['ci95'][1])}]" for x in lv)
    assert f"| tuned PD on 22 coupling kernels | {row} | |" in doc
    assert t["test_seed"] == 20_261_227 and f"| coupling (test seed {t['test_seed']}) |" in doc
    for value, name in ((1, "22 coupling kernels, one run"), (0, "22 coupling kernels, the best of 4 runs")):
        cells = {c["level"]: c for c in t["cells"] if c["value"] == value}
        got = [f"{pct(cells[x]['median'])} ({pct(cells[x]['min'])}, {pct(cells[x]['max'])})" for x in lv]
        c8 = cells[8.0]
        line = next(x for x in doc.splitlines() if x.startswith(f"| learned, {name} |"))
        assert line.replace("**", "") == (f"| learned, {name} | {' | '.join(got)} | {pct(c8['iqm'])} "
                                          f"[{pct(c8['iqm_ci95'][0])}, {pct(c8['iqm_ci95'][1])}] |"), line
    assert [e["kept"] for e in t["restarts"]] == [3, 0, 1, 0, 2, 3, 0, 0, 0, 3]  # as the report's bold cells


def test_the_per_factor_table_is_the_studys():
    """docs/perception.md's table of the per-factor study: every PD and learned cell from
    results/factors_final/table.json, block by block in the order of the study's values."""
    import json

    root = os.path.dirname(README)
    t = json.load(open(os.path.join(root, "results", "factors_final", "table.json")))
    doc = open(os.path.join(root, "docs", "perception.md")).read()
    section = doc.split("## Retuned and trained for one factor at a time")[1].split("\n## ")[0]
    pct = lambda x: f"{100 * x:.1f}"  # noqa: E731
    value, checked = -1, 0
    for line in [x for x in section.splitlines() if x.startswith("| ")][1:]:  # after the header
        cells = [c.strip().replace("**", "") for c in line.strip().strip("|").split("|")]
        if cells[0].startswith("*"):  # a block: the next value of the study
            value += 1
            assert cells[0].strip("*").startswith(t["values"][value]["label"].split(",")[0]), (cells[0], value)
            continue
        level = float(cells[0].split("x")[0])
        ref = {r["coupling"]: r for r in t["reference"] if r["value"] == value and r["level"] == level}
        for cell, coupling in zip(cells[1:5], ("none", "first_guess_pd", "tuned_pd", "hand"), strict=True):
            if cell:
                r = ref[coupling]
                assert cell in (pct(r["success_rate"]), f"{pct(r['success_rate'])} [{pct(r['ci95'][0])}, "
                                f"{pct(r['ci95'][1])}]"), (value, level, coupling, cell)
        c = next(c for c in t["cells"] if c["value"] == value and c["level"] == level)
        assert cells[5] == f"{pct(c['median'])} ({pct(c['min'])}, {pct(c['max'])})", (value, level, cells[5])
        checked += 1
    assert value == len(t["values"]) - 1 and checked == 8 * (len(t["values"]) - 1) + 5
