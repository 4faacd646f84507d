"""The step-based learners' study (mjx_ballcup/rl_study.py, experiments/ppo.py): its budget arithmetic, its report
from a store, a tiny run end to end (long set)."""

import json
import os
import subprocess
import sys

import pytest

import mjx_ballcup as mb
from mjx_ballcup import rl_study
from mjx_ballcup import store as store_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_power_steps_counts_every_rollout_of_the_main_job():
    cfg = mb.default_config()
    # phase (a): 40 iterations of 1 rollout; phase (b): 20 iterations of 60 samples x 4 starts; 200 steps each
    assert rl_study.power_steps(cfg) == (40 * 1 + 20 * 60 * 4) * 200 == 968_000
    paper = mb.preset("paper")  # monitoring starts count too: 8 per iteration in the paper's phase (b)
    assert rl_study.power_steps(paper) == (40 + 100 * (4 + 8)) * 200


def test_the_report_is_the_store_s(tmp_path):
    out = str(tmp_path / "s")
    fixed = dict(steps=1000, levels=[4.0], num=10, starts_seed=1_000_003, num_evals=2, env={"reward": "shaped"},
                 settings={"a": {}}, task={}, power_steps=968_000)
    st = store_lib.Store.open(out, rl_study.KEY_FIELDS, fixed)
    row = lambda setting, seed, steps, k, wall=1.0: dict(  # noqa: E731
        setting=setting, seed=seed, steps=steps, wall_s=wall, level=4.0, starts_seed=1_000_003, num=10, successes=k,
        success_rate=k / 10, mean_return=0.0, diverged=0)
    st.add([row("tuned_pd", -1, 0, 9, 0.0), row("learned", -1, 968_000, 10, 0.0),
            row("a", 0, 0, 0), row("a", 0, 1024, 3, 5.0), row("a", 1, 0, 0), row("a", 1, 1024, 5, 7.0),
            row("a", 2, 0, 1)])  # seed 2 has no second point yet: that point is left out, not a median of two
    t = rl_study.write_report(out, log=None)
    pts = t["curves"]["a"]["4.0"]["points"]
    assert [p["steps"] for p in pts] == [0]  # 1024 lacks seed 2
    st.add([row("a", 2, 1024, 4, 6.0)])
    t = rl_study.write_report(out, log=None)
    last = t["curves"]["a"]["4.0"]["points"][-1]
    assert (last["steps"], last["median"], last["min"], last["max"], last["wall_s"]) == (1024, 40.0, 30.0, 50.0, 6.0)
    assert t["references"]["tuned_pd"]["4.0"]["success"] == 90.0
    assert t["references"]["learned"]["4.0"]["steps"] == 968_000
    report = open(os.path.join(out, "report.md")).read()
    assert "10 validation starts of seed 1000003" in report
    assert "| PPO a (3 seeds) | 40.0 (30.0, 50.0) at 1,024 |" in report
    assert "| tuned_pd | 90.0 [" in report and os.path.getsize(os.path.join(out, "curves.png")) > 1000
    assert json.load(open(os.path.join(out, "table.json")))["curves"]["a"]["4.0"]["seeds"] == [0, 1, 2]


def test_the_script_refuses_what_it_cannot_run(tmp_path):
    res = subprocess.run([sys.executable, os.path.join(ROOT, "experiments/ppo.py"), "final", "--out",
                          str(tmp_path / "x")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "final needs --setting NAME" in res.stderr
    res = subprocess.run([sys.executable, os.path.join(ROOT, "experiments/ppo.py"), "tune", "--out",
                          str(tmp_path / "x"), "--setting", "shaped", "paper"], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 2 and "one environment" in res.stderr


@pytest.mark.slow
def test_a_tiny_study_runs_resumes_and_reports(tmp_path):
    pytest.importorskip("brax")
    out = str(tmp_path / "ppo")
    cmd = [sys.executable, os.path.join(ROOT, "experiments/ppo.py"), "tune", "--out", out, "--setting", "shaped",
           "--steps", "3000", "--evals", "2", "--num", "4"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = store_lib.Store.read(out).rows()
    ppo = [r for r in rows if r["setting"] == "shaped"]
    assert sorted({r["steps"] for r in ppo})[0] == 0 and max(r["steps"] for r in ppo) >= 3000
    assert {r["level"] for r in ppo} == {1.0, 2.0, 3.0, 4.0, 5.0} and all(r["num"] == 4 for r in ppo)
    assert {r["setting"] for r in rows} == {"shaped", "tuned_pd", "learned"}
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0 and "shaped seed 0: stored" in again.stdout
    assert len(store_lib.Store.read(out).rows()) == len(rows)
    assert "| PPO shaped (1 seeds) |" in open(os.path.join(out, "report.md")).read()


def test_readme_and_docs_quote_the_committed_tuning():
    """The PPO numbers in the README and docs/rl.md are results/ppo_tune/table.json's."""
    import re

    t = json.load(open(os.path.join(ROOT, "results/ppo_tune/table.json")))
    best = t["curves"]["shaped"]["4.0"]["points"][-1]
    learned = t["references"]["learned"]["4.0"]
    readme = " ".join(open(os.path.join(ROOT, "README.md")).read().split())
    m = re.search(r"catches (\d+) % at 4x after ([\d.]+)M env steps .*?PoWER's coupling: ([\d.]+) % after ([\d.]+)M",
                  readme)
    assert m, "the README's PPO sentence"
    assert (float(m[1]), float(m[2]), float(m[3]), float(m[4])) == (
        round(best["median"]), round(best["steps"] / 1e6, 1), learned["success"], round(learned["steps"] / 1e6, 2))
    docs = " ".join(open(os.path.join(ROOT, "docs/rl.md")).read().split())
    shaped = t["curves"]["shaped"]
    assert " / ".join(f"{shaped[str(x)]['points'][-1]['median']:.1f}" for x in t["fixed"]["levels"]) in docs
    assert f"after {best['wall_s']:.0f} s of training" in docs
    for name in ("shaped_gamma0.99", "shaped_lr3e-4"):
        assert f"{t['curves'][name]['4.0']['points'][-1]['median']:.1f} %" in docs, name
    assert f"tuned PD catches {t['references']['tuned_pd']['4.0']['success']:.1f} %" in docs
