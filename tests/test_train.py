"""The compiled PoWER iteration: compiles once, scan == loop, seeds as a vmap, checkpoints and resume."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_ballcup import coupling, dmp, pipeline, train
from mjx_ballcup import demonstration as demo_lib

HORIZON = 200  # the full 2 s: shorter rollouts never reach the rim, every return would be 0


@pytest.fixture(scope="module")
def setup(env):
    coupled = coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=91), num_coupling_kernels=11)
    weights, prim = pipeline.imitate(coupled, demo_lib.load())
    weights = coupling.hand_tuned(coupled, prim, weights.w)
    lcfg = train.LearnConfig(num_samples=3, num_conditions=2, horizon=HORIZON)
    problem, theta0 = train.make_problem(env, coupled, prim, weights, lcfg)
    traces = []
    iteration, pcfg = train.make_iteration(problem, lcfg)

    def counted(state, hp):
        traces.append(1)
        return iteration(state, hp)

    hp = train.hyper_params(sigma_w=5.0, sigma_kappa=1.0, sigma_delta=0.5, pos_std=0.01, vel_std=0.1)
    return dict(iteration=iteration, step=jax.jit(counted), traces=traces, pcfg=pcfg, theta0=theta0, hp=hp,
                lcfg=lcfg, problem=problem)


def test_iteration_compiles_once_and_moves(setup):
    s = setup
    state = train.init_learner(s["pcfg"], s["theta0"], jax.random.key(0))
    moved = []
    for _ in range(3):
        before = np.asarray(state.power.mean)
        state, m = s["step"](state, s["hp"])
        moved.append(not np.array_equal(before, np.asarray(state.power.mean)))
        assert not (bool(m.all_zero) and moved[-1])  # all_zero means theta did not move
    assert len(s["traces"]) == 1
    assert any(moved)  # the rollouts reach the rim: returns are non-zero and theta moves
    assert int(state.power.iteration) == 3
    assert np.all(np.isfinite(np.asarray(state.power.mean)))
    assert 0.0 <= float(m.success_rate) <= 1.0 and int(m.diverged) == 0


def test_scan_equals_python_loop(setup):
    s = setup
    state0 = train.init_learner(s["pcfg"], s["theta0"], jax.random.key(1))
    looped, hist = train.run_loop(s["step"], state0, s["hp"], 3, rollouts_per_iteration=6, log=None)
    scanned, m = jax.jit(lambda st, hp: train.run_scan(s["iteration"], st, hp, 3))(state0, s["hp"])
    np.testing.assert_array_equal(np.asarray(scanned.power.mean), np.asarray(looped.power.mean))
    np.testing.assert_array_equal(np.asarray(m.mean_return), hist["mean_return"])


def test_seeds_and_sigmas_are_a_vmap(setup):
    s = setup
    keys = jax.random.split(jax.random.key(2), 2)
    states = jax.vmap(lambda k: train.init_learner(s["pcfg"], s["theta0"], k))(keys)
    hps = jax.tree.map(lambda a: jnp.stack([a, a * 0.5]), s["hp"])
    fn = jax.jit(jax.vmap(lambda st, hp: train.run_scan(s["iteration"], st, hp, 2)))
    out, metrics = fn(states, hps)
    assert metrics.mean_return.shape == (2, 2)
    assert not np.allclose(np.asarray(out.power.mean[0]), np.asarray(out.power.mean[1]))
    # each member equals its own single run
    single, _ = jax.jit(lambda st, hp: train.run_scan(s["iteration"], st, hp, 2))(
        jax.tree.map(lambda a: a[1], states), jax.tree.map(lambda a: a[1], hps))
    np.testing.assert_allclose(np.asarray(out.power.mean[1]), np.asarray(single.power.mean), rtol=1e-5, atol=1e-5)


def test_resume_matches_an_uninterrupted_run_bit_for_bit(setup, tmp_path):
    s = setup
    state0 = train.init_learner(s["pcfg"], s["theta0"], jax.random.key(3))
    full, hist_full = train.run_loop(s["step"], state0, s["hp"], 4, rollouts_per_iteration=6, log=None)
    ck = str(tmp_path / "ck")
    train.run_loop(s["step"], state0, s["hp"], 4, rollouts_per_iteration=6, checkpoint_dir=ck, checkpoint_every=2,
                   max_iterations=2, log=None)  # interrupted after 2
    resumed, hist = train.run_loop(s["step"], state0, s["hp"], 4, rollouts_per_iteration=6, checkpoint_dir=ck,
                                   checkpoint_every=2, resume=True, log=None)
    for a, b in zip(jax.tree.leaves(resumed.power), jax.tree.leaves(full.power)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(hist["mean_return"], hist_full["mean_return"])


def test_missing_incompatible_and_corrupt_checkpoints(setup, tmp_path):
    s = setup
    state0 = train.init_learner(s["pcfg"], s["theta0"], jax.random.key(4))
    with pytest.raises(train.CheckpointError, match="nothing to resume"):
        train.load_checkpoint(str(tmp_path / "none"), state0)
    ck = str(tmp_path / "ck")
    train.run_loop(s["step"], state0, s["hp"], 1, rollouts_per_iteration=6, checkpoint_dir=ck, checkpoint_every=1,
                   log=None)
    other = train.init_learner(train.power.PowerConfig(num_dims=5, num_samples=2), jnp.zeros(5), jax.random.key(0))
    with pytest.raises(train.CheckpointError, match="does not fit"):
        train.load_checkpoint(ck, other)
    for root, _, files in os.walk(ck):  # corrupt every stored file
        for f in files:
            with open(os.path.join(root, f), "wb") as fh:
                fh.write(b"\x00garbage")
    with pytest.raises(train.CheckpointError):
        train.load_checkpoint(ck, state0)


def test_policy_file_round_trip_and_errors(setup, tmp_path):
    s = setup
    prim = s["problem"].primitive
    params = coupling.PolicyParams(s["problem"].unravel(s["theta0"]), prim)
    path = str(tmp_path / "policy.npz")
    pipeline.save_policy(path, s["problem"].coupled, params, dict(note="test"))
    coupled, back, meta = pipeline.load_policy(path)
    assert coupled == s["problem"].coupled and meta == dict(note="test")
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(pipeline.PolicyFileError, match="no policy file"):
        pipeline.load_policy(str(tmp_path / "missing.npz"))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(pipeline.PolicyFileError, match="not a readable"):
        pipeline.load_policy(str(bad))
    nan = params._replace(weights=params.weights._replace(w=params.weights.w.at[0, 0].set(jnp.nan)))
    pipeline.save_policy(str(tmp_path / "nan.npz"), s["problem"].coupled, nan)
    with pytest.raises(pipeline.PolicyFileError, match="NaN"):
        pipeline.load_policy(str(tmp_path / "nan.npz"))


def test_wilson_interval():
    lo, hi = pipeline.wilson_interval(50, 100)
    assert lo < 0.5 < hi and abs((hi - lo) - 0.192) < 0.01
    assert pipeline.wilson_interval(0, 10)[0] == 0.0 and pipeline.wilson_interval(10, 10)[1] == 1.0


def test_kernel_activation_basis_of_the_problem(setup, env):
    s = setup
    lcfg = train.LearnConfig(num_samples=3, num_conditions=2, horizon=HORIZON, time_varying=True, adapt_variance=True)
    problem, theta0 = train.make_problem(env, s["problem"].coupled, s["problem"].primitive,
                                         s["problem"].unravel(s["theta0"]), lcfg)
    assert problem.log_basis.shape == (HORIZON, theta0.size)
    n = s["problem"].coupled.dmp.num_kernels
    m = s["problem"].coupled.num_coupling_kernels
    basis = np.exp(np.asarray(problem.log_basis))
    # within a group, W sums to at most 1 over the kernels at every step (the diagonal of a projection)
    w_block = basis[:, : n * 3].reshape(HORIZON, n, 3)
    assert np.all(w_block.sum(1) <= 1.0 + 1e-5) and np.all(w_block.sum(1) > 0.2)
    # early kernels act early, late ones late: the activation peaks move forward in time
    peaks = w_block[:, :, 0].argmax(0)
    assert np.all(np.diff(peaks) >= 0) and peaks[0] == 0
    kappa = basis[:, n * 3 : n * 3 + m * 9].reshape(HORIZON, m, 3, 3)
    np.testing.assert_array_equal(kappa[:, :, 0, 0], kappa[:, :, 2, 1])  # the same kernel for every k, d
    iteration, pcfg = train.make_iteration(problem, lcfg)
    assert pcfg.adapt_variance  # (the compiled iteration with both options runs in tests/test_cli.py)
