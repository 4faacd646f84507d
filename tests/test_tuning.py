"""The tuned PD baseline: the gain vector's conversion, the candidate evaluator against the package's one-policy
evaluator on the same starts, and experiments/robust.py end to end at tiny sizes."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from mjx_ballcup import coupling, evaluation, policyfile, tuning
from mjx_ballcup import env as env_lib
from mjx_ballcup import rollout as rollout_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POLICY_A = policyfile.shipped("reproduce_a_hand")


def test_gain_vector_clips_what_must_be_non_negative_and_round_trips():
    g = tuning.from_vector(np.array([-5.0, 200.0, -30.0, 1.0, -2.0, 0.5, -0.1]))
    np.testing.assert_allclose(np.asarray(g.kp), [0.0, 200.0, -30.0])  # kp_z may be negative
    np.testing.assert_allclose(np.asarray(g.kd), [1.0, 0.0, 0.5])
    assert float(g.t_on) == 0.0
    back = tuning.from_dict(json.loads(json.dumps(tuning.as_dict(g))))
    for a, b in zip(back, g):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_candidate_evaluator_equals_one_policy_at_a_time(env):
    """All candidates x starts in one program give each candidate's success and return exactly as the package's
    evaluator of one policy (a different program) on the same starts."""
    coupled, params, _ = policyfile.load_policy(POLICY_A)
    rcfg = rollout_lib.RolloutConfig()  # the whole 2 s: the returns come at the rim crossing
    thetas = np.array([[200.0, 350.0, 30.0, 3.0, 0.0, 0.0, 0.1], [20.0, 20.0, 0.0, 4.0, 4.0, 0.0, 0.0]], np.float32)
    keys = jax.random.split(jax.random.key(5), 4)
    task = env_lib.noise(3.0)
    data = jax.vmap(lambda k: env_lib.reset(k, env, task))(keys)
    ev = tuning.make_candidate_evaluator(env, coupled, rcfg)
    sig = jax.device_get(ev(*jax.device_get((params, thetas, data))))
    one = evaluation.make_evaluator(env, coupled, rcfg)
    for c, th in enumerate(thetas):
        w = tuning.pd_weights(coupled, params.primitive, params.weights.w, tuning.from_vector(th))
        ref = jax.device_get(one(coupling.PolicyParams(w, params.primitive), keys, task))
        # two programs batch differently: float32 rounding moves the ball by micrometres over 2 s of contacts
        # (a return differs by ~1e-3 relative: alpha * d(dist^2) ~ 1e-3, i.e. ~3 um at a 1.6 cm miss)
        np.testing.assert_allclose(sig.ret[c], ref.ret, rtol=5e-3, atol=1e-9)
        np.testing.assert_array_equal(sig.success[c], ref.success)
    assert not np.array_equal(sig.success[0], sig.success[1]) or not np.allclose(sig.ret[0], sig.ret[1])


@pytest.mark.slow
def test_robust_script_tiny_end_to_end_and_a_rerun_that_skips(tmp_path):
    pp = tmp_path / "pp"  # the paper stage tests the paper protocol's policies: a tiny run of its own
    res = subprocess.run([sys.executable, os.path.join(ROOT, "experiments/paper_protocol.py"), "--out", str(pp),
                          "--quick", "--studies", "b"], capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-3000:]
    out = tmp_path / "rb"
    cmd = [sys.executable, os.path.join(ROOT, "experiments/robust.py"), "--out", str(out), "--quick",
           "--paper-protocol", str(pp), "--paper-variants", "paper"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-3000:]
    for f in ("meta.json", "pd_search.json", "policy_tuned_pd.npz", "ablation.json", "test.json", "creplay.json",
              "policy_learned.npz", "report.md", "robustness.png", "final/seed0/phase_b/metrics.csv",
              "ablation/start_zero/seed1/phase_b/policy.npz"):
        assert (out / f).exists(), f
    test = json.loads((out / "test.json").read_text())
    assert {r["noise_scale"] for r in test["learned"]} == {0.0, 3.0}
    assert all(r["n"] == 1 for r in test["learned"] if r["noise_scale"] == 0.0)  # the nominal start, once
    crep = json.loads((out / "creplay.json").read_text())
    assert set(crep) == {"tuned_pd@3", "learned@3"} and all(r["n"] == 2 for r in crep.values())
    report = (out / "report.md").read_text()
    assert "Tuned PD" in report and "Ablation" in report and "C MuJoCo" in report and "Long runs" in report
    # the long stage: one run extended from 1 to 2 iterations on resume, evaluated at both points
    long = json.loads((out / "long.json").read_text())
    assert set(long) == {"seed0@1", "seed0@2"} and long["seed0@2"]["trials"] == 2 * long["seed0@1"]["trials"]
    assert "long seed 0: resumed from iteration 1" in res.stdout
    assert (out / "long/seed0/phase_b/metrics.csv").read_text().count("\n") == 3  # header + 2 iterations
    assert (out / "long_curves.png").exists()
    # the shipped policies are evaluable by the CLI
    from mjx_ballcup import policyfile

    _, pd, meta = policyfile.load_policy(str(out / "policy_tuned_pd.npz"))
    assert meta["coupling"] == "tuned PD" and np.abs(np.asarray(pd.weights.kappa)).max() > 0
    before = (out / "test.json").read_text()
    res = subprocess.run(cmd + ["--stages", "final", "test", "report"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.count("finished earlier, skipped") == 2  # the two seeds of the final recipe
    assert (out / "test.json").read_text() == before
    # the paper protocol's policies (its tiny run: 2 seeds) on the same test starts
    paper = json.loads((out / "paper_test.json").read_text())
    assert set(paper) == {"paper"} and all(e["seeds"] == 2 and e["num"] == 4 for e in paper.values())
    assert {r["noise_scale"] for r in paper["paper"]["rows"]} == {0.0, 3.0} and "paper protocol (paper" in report
    # a level added later: only it is evaluated, merged in order, and the shipped learned policy stays
    shipped = (out / "policy_learned.npz").read_bytes()
    res = subprocess.run(cmd + ["--stages", "test", "--test-levels", "0", "1", "3"], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "test: levels 1x added" in res.stdout
    test = json.loads((out / "test.json").read_text())
    assert [r["noise_scale"] for r in test["learned"]] == [0.0, 0.0, 1.0, 1.0, 3.0, 3.0]  # 2 seeds each
    assert [r["noise_scale"] for r in test["baselines"]["tuned_pd"]] == [0.0, 1.0, 3.0]
    assert set(test["learned_table"]) == {"0.0", "1.0", "3.0"} and test["added"][0]["levels"] == [1.0]
    assert (out / "policy_learned.npz").read_bytes() == shipped
    res = subprocess.run(cmd + ["--stages", "test", "--test-levels", "2", "--test-num", "8"], capture_output=True,
                         text=True, timeout=600)
    assert res.returncode != 0 and "--test-num 4" in res.stderr  # other starts: refused, not merged
    # a curriculum: consecutive programs at rising noise, one iteration each here, each its own run folder
    res = subprocess.run(cmd + ["--stages", "ablation", "--ablation", "curriculum", "--dev-iterations", "3"],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    abl = json.loads((out / "ablation.json").read_text())
    assert abl["curriculum"]["trials"] == 3 * abl["base"]["trials"]  # base: 1 iteration at --quick
    for k, lv in enumerate((2, 3, 4)):
        c = json.loads((out / f"ablation/curriculum/seed1/stage{k}_{lv}x/config.json").read_text())
        assert (c["phase_b"]["noise_scale"], c["phase_b"]["iterations"], c["seed"]) == (lv, 1, 1 + 1000 * k)
