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
from mjx_ballcup.store import Store

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POLICY_A = policyfile.shipped("reproduce_a_hand")


def test_gain_vector_clips_what_must_be_non_negative_and_round_trips():
    g = tuning.from_vector(np.array([-5.0, 200.0, -30.0, 1.0, -2.0, 0.5, -0.1]))
    np.testing.assert_allclose(np.asarray(g.kp), [0.0, 200.0, -30.0])  # kp_z may be negative
    np.testing.assert_allclose(np.asarray(g.kd), [1.0, 0.0, 0.5])
    assert float(g.t_on) == 0.0
    back = tuning.from_dict(json.loads(json.dumps(tuning.as_dict(g))))
    for a, b in zip(back, g, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b))


def test_the_local_grid_by_hand():
    theta = np.array([200.0, 300.0, 30.0, 1.0, 0.0, 0.0, 0.1], np.float32)
    grid = tuning.local_grid(theta)
    np.testing.assert_array_equal(grid[0], theta)
    kp_steps, kpz, kd, t_on = tuning.GRID_STEPS  # 40, 20, 1.5, 0.075
    assert (kp_steps, kpz, kd, t_on) == (40.0, 20.0, 1.5, 0.075)
    # kp_x and kp_y move together, the rest fixed
    np.testing.assert_allclose(grid[1], [120.0, 220.0, 30.0, 1.0, 0.0, 0.0, 0.1])
    np.testing.assert_allclose(grid[8], [200.0, 300.0, 70.0, 1.0, 0.0, 0.0, 0.1])
    # kd - 3 and kd - 1.5 both clip to 0 (as the coupling reads them): one point, not two
    np.testing.assert_allclose(grid[9], [200.0, 300.0, 30.0, 0.0, 0.0, 0.0, 0.1])
    np.testing.assert_allclose(grid[10], [200.0, 300.0, 30.0, 2.5, 1.5, 1.5, 0.1])
    np.testing.assert_allclose(grid[12], [200.0, 300.0, 30.0, 1.0, 0.0, 0.0, 0.0])  # t_on 0.1 - 0.15, clipped
    np.testing.assert_allclose(grid[13, 6], 0.025, rtol=1e-6)
    assert len(grid) == 1 + 4 + 4 + 3 + 4 + 6 and len({tuple(g) for g in grid}) == len(grid)
    np.testing.assert_array_equal(grid[-6:, 0], tuning.PLAIN_KP)
    assert not grid[-6:, 2:].any() and np.array_equal(grid[-6:, 0], grid[-6:, 1])


def test_the_choice_keeps_the_incumbent_unless_clearly_beaten():
    """choose() on a made-up validator: success per start decided by kp_x alone."""
    def validate(thetas, table):
        thetas = np.asarray(thetas)
        return np.stack([[table.get(float(t[0]), np.zeros(8, bool))] for t in thetas])  # (C, 1 level, 8 starts)

    runs = [dict(theta=[200.0, 200, 0, 0, 0, 0, 0]), dict(theta=[180.0, 180, 0, 0, 0, 0, 0])]
    inc = np.array([150.0, 150, 0, 0, 0, 0, 0])
    six = np.array([1, 1, 1, 1, 1, 1, 0, 0], bool)
    table = {200.0: six, 150.0: np.array([1, 1, 1, 1, 1, 0, 0, 0], bool)}  # one start apart: not clear
    theta, grid, c = tuning.choose(lambda th: validate(th, table), runs, inc)
    assert c["source"] == "incumbent" and c["best"] == "run 0" and np.array_equal(theta, inc)
    d = six.astype(float) - table[150.0]
    assert c["margin"] == pytest.approx(1 / 8) and c["paired_se"] == pytest.approx(np.std(d, ddof=1) / np.sqrt(8))
    assert c["validation_success"] == [5 / 8] and c["best_validation_success"] == [6 / 8]
    assert grid[0]["gains"]["kp"][:2] == [200.0, 200.0]  # the grid is around the best run (run 0)
    table[150.0] = np.zeros(8, bool)  # six starts apart: the best replaces it
    theta, _, c = tuning.choose(lambda th: validate(th, table), runs, inc)
    assert c["source"] == "run 0" and np.array_equal(theta, runs[0]["theta"])
    table[120.0] = np.ones(8, bool)  # kp 120 is the grid's first kp step down from 200: a grid point wins
    theta, _, c = tuning.choose(lambda th: validate(th, table), runs, inc)
    assert c["source"] == "grid 1" and theta[0] == 120.0 and c["validation_success"] == [1.0]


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
    assert [r["seed"] for r in pd["runs"]] == [11, 12] and len(pd["grid"]) > 10
    assert all(len(r["history"][-1]["validation_success"]) == 1 for r in pd["runs"])
    # the incumbent is the script's earlier gains, and its validation score the package's evaluation of that PD on
    # the same validation starts
    import importlib.util

    spec = importlib.util.spec_from_file_location("robust_script", os.path.join(ROOT, "experiments/robust.py"))
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert pd["incumbent"] == script.EARLIER_PD
    coupled, params, _ = policyfile.load_policy(POLICY_A)
    w = tuning.pd_weights(coupled, params.primitive, params.weights.w, tuning.from_dict(pd["incumbent"]))
    rcfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt)
    row, = evaluation.success_by_level(env_lib.load(), coupled, rcfg, [coupling.PolicyParams(w, params.primitive)],
                                       [3.0], 4, seeds.VALIDATION_SEED, backend="c")
    c = pd["choice"]
    assert c["incumbent_validation_success"] == [row["success_rate"]]
    assert (c["source"] == "incumbent") == (not c["margin"] > tuning.MARGIN_SE * c["paired_se"])
    assert "## Convergence" in (root / "robust_pd" / "report.md").read_text()
    fixed = {n: Store.read(str(root / f"robust_{n}")).fixed for n in ("ablation", "final", "long")}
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
    # the shipped seed: the median by validation success (tiny: 4 starts), its test rows the study's
    shipped = json.loads((root / "robust_final" / "shipped.json").read_text())
    scores = {int(s): np.mean(v) for s, v in shipped["scores"].items()}
    assert sorted(scores) == [100, 101] and shipped["seed"] == min(scores, key=lambda s: (scores[s], s))
    learned = json.loads((root / "policies" / "robust_learned.json").read_text())
    assert learned["seed"] == shipped["seed"] and learned["test"]["test_seed"] == seeds.TEST_SEED
    assert [r["success_rate"] for r in learned["test"]["rows"]] == [
        r["success_rate"] for r in sorted(rows, key=lambda r: r["level"])
        if r["coupling"] == "learned" and r["seed"] == shipped["seed"]]
    pd_policy = json.loads((root / "policies" / "robust_tuned_pd.json").read_text())
    assert [r["success_rate"] for r in pd_policy["test"]["rows"]] == [
        r["success_rate"] for r in sorted(rows, key=lambda r: r["level"]) if r["coupling"] == "tuned_pd"]
    assert "/" + "work" not in json.dumps(learned)
    long = json.loads((root / "robust_long" / "table.json").read_text())
    assert long["points"] == [1, 2] and {h["iteration"] for h in long["heldout"]} == {1, 2, None}
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "compiled in" not in res.stdout, res.stdout[-3000:]  # nothing left to run
    # a third restart extends the record: only the new run runs, the earlier choice is its incumbent and stays in
    # the record, the rollouts add up; asking for fewer runs than the record holds is refused
    size = dict(tuning.SEARCH, **tuning.SEARCH_QUICK) | dict(restarts=3)
    ext = tuning.search_into(str(root / "robust_pd"), "reproduce_a_hand", **size, incumbent=script.EARLIER_PD,
                             backend="c", log=lambda m: None)
    assert ext["runs"][:2] == pd["runs"] and ext["runs"][2]["seed"] == 13 and ext["restarts"] == 3
    assert ext["earlier_choices"] == [dict(restarts=2, gains=pd["gains"], grid=pd["grid"], choice=pd["choice"])]
    assert ext["choice"]["incumbent_validation_success"] == pd["choice"]["validation_success"]
    # 4 starts x 1 level: the 3 runs' one scored mean each, then each choice's finals, grid and incumbent
    assert ext["rollouts"] == dict(training=3 * 4 * 4, validation=4 * (3 + (2 + len(pd["grid"]) + 1)
                                                                       + (3 + len(ext["grid"]) + 1)))
    assert ext["rollouts"]["training"] == pd["rollouts"]["training"] + 16
    assert "Earlier, from the first 2 runs" in (root / "robust_pd" / "report.md").read_text()
    with pytest.raises(ValueError, match="may only add restarts"):
        tuning.search_into(str(root / "robust_pd"), "reproduce_a_hand", **(size | dict(restarts=2)),
                           incumbent=script.EARLIER_PD, backend="c", log=lambda m: None)


@pytest.mark.slow
def test_a_search_under_a_condition_runs_its_rollouts_under_it(tmp_path, env):
    """search_into with task changes: its record names them (a nominal record has no such key), the validation
    scores the gains under the condition (as mb.evaluate does on the same starts), and a nominal rerun into the same
    folder is refused."""
    import mjx_ballcup as mb
    from mjx_ballcup import config

    changes = {"task.latency": 0.02, "task.string_length_std": 0.005, "task.damping_std": 0.2}
    size = dict(noise_scale=4.0, seed=11, iterations=1, candidates=4, starts=4, restarts=1,
                validation=dict(seed=7, num=8, levels=(4.0,)))
    rec = tuning.search_into(str(tmp_path / "pd"), "reproduce_a_hand", **size, backend="c", log=lambda m: None,
                             task=changes)
    assert rec["task"] == changes and rec["rollouts"]["training"] == 16
    cfg = config.override(config.default_config(), changes)
    coupled, params, _ = policyfile.load_policy(policyfile.resolve("reproduce_a_hand"))
    validate = tuning.make_validator(env, coupled, params, seed=7, num=8, levels=(4.0,), backend="c",
                                     condition=cfg)
    theta = np.asarray(rec["runs"][0]["theta"] if "runs" in rec else tuning.RESTARTS[0], np.float32)
    w = tuning.pd_weights(coupled, params.primitive, params.weights.w, tuning.from_vector(theta))
    rows = mb.evaluate((coupled, coupling.PolicyParams(w, params.primitive)), noise_scales=(4.0,), num=8, seed=7,
                       task=cfg.task, log=None)
    assert validate(theta[None])[0, 0].sum() == rows[0]["successes"]
    nominal = tuning.make_validator(env, coupled, params, seed=7, num=8, levels=(4.0,), backend="c")
    assert not np.array_equal(validate(theta[None]), nominal(theta[None]))  # the condition changes the outcomes
    with pytest.raises(ValueError, match="holds a search"):
        tuning.search_into(str(tmp_path / "pd"), "reproduce_a_hand", **size, backend="c", log=lambda m: None)
