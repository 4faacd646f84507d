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
    """experiments/robust.py at tiny sizes: the PD search's record, the ablation on validation starts, the final
    seeds (none an ablation run) on test starts with the reference couplings, the long runs' held-out points; one
    number of each study recomputed from its rows; a rerun runs nothing."""
    from test_sweep import read_rows

    from mjx_ballcup import seeds

    root = tmp_path / "rb"
    cmd = [sys.executable, os.path.join(ROOT, "experiments/robust.py"), "--root", str(root), "--quick"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-3000:]
    pd = json.loads((root / "robust_pd" / "pd_search.json").read_text())
    assert (pd["seed"], pd["iterations"], pd["base_policy"]) == (11, 1, "reproduce_a_hand") and len(pd["history"]) == 1
    fixed = {n: json.loads((root / f"robust_{n}" / "store.json").read_text())["fixed"]
             for n in ("ablation", "final", "long")}
    assert [v["label"] for v in fixed["ablation"]["values"]] == ["base", "start_zero"]
    assert fixed["ablation"]["test_seed"] == fixed["long"]["test_seed"] == seeds.VALIDATION_SEED
    assert fixed["final"]["test_seed"] == seeds.TEST_SEED
    # the final seeds share no learning run with the ablation that chose the recipe
    assert not set(fixed["final"]["seeds"]) & set(fixed["ablation"]["seeds"]) and fixed["final"]["seeds"] == [100, 101]
    final = json.loads((root / "robust_final" / "table.json").read_text())
    rows = [r for r in read_rows(root / "robust_final") if r["kind"] == "eval"]
    assert {r["coupling"] for r in rows} == {"none", "first_guess_pd", "tuned_pd", "learned"}
    assert all(r["num"] == 1 for r in rows if r["level"] == 0.0)  # the nominal start, once
    cell = next(c for c in final["cells"] if c["level"] == 3.0)
    want = sorted(r["success_rate"] for r in rows if r["coupling"] == "learned" and r["level"] == 3.0)
    assert sorted(cell["per_seed"]) == want and cell["median"] == float(np.median(want))
    long = json.loads((root / "robust_long" / "table.json").read_text())
    assert long["points"] == [1, 2] and {h["iteration"] for h in long["heldout"]} == {1, 2, None}
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "compiled in" not in res.stdout, res.stdout[-3000:]  # nothing left to run
