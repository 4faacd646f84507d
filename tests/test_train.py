"""The compiled iteration against a plain reference of the same update, scan == loop, seeds as a vmap (also
sharded), checkpoints and resume, strategies behind one interface."""

import os
import signal
import time
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_ballcup import rollout as rollout_lib
from mjx_ballcup import strategies, train
from mjx_ballcup.strategies import cem, power
from mjx_ballcup.types import Evaluation

D, T = 3, 4  # a toy problem: parameters in R^3, "rollouts" of 4 steps


class ToySignals(NamedTuple):
    ret: jax.Array
    log_ret: jax.Array
    log_rewards: jax.Array
    success: jax.Array
    diverged: jax.Array


class ToyTask(NamedTuple):
    pos_std: jax.Array
    alpha: jax.Array


def toy_problem():
    """A start is a point d = pos_std * N(0, I); a sample theta run from start d earns one reward
    exp(-alpha |theta - d - c|^2) at the last step (c fixed): which start a sample ran from changes its return."""
    c = jnp.array([0.3, -0.2, 0.1])

    def reset(key, task):
        return task.pos_std * jax.random.normal(key, (D,))

    def rollout(theta, d):
        return (theta, d), d

    def signals(traj, task):
        theta, d = traj
        lr = -task.alpha * jnp.sum((theta - d - c) ** 2)
        log_rewards = jnp.full((T,), -jnp.inf).at[-1].set(lr - jnp.log(T))
        ret = jnp.exp(lr) / T
        return ToySignals(ret=ret, log_ret=lr - jnp.log(T), log_rewards=log_rewards, success=ret > 0.1 / T,
                          diverged=jnp.zeros((), bool))

    basis = jnp.zeros((T, D))  # log W = 0: every parameter acts at every step
    return train.Problem(reset=reset, rollout=rollout, signals=signals, group=np.zeros(D, np.int32), log_basis=basis), c


def reference_power_iteration(problem, state, hp, s, p, e, common=True):
    """The iteration written out plainly in NumPy for PoWER with an empty buffer and reuse_history=False.
    ``common``: every sample on the same P starts; else sample i on starts i*P .. i*P+P-1 of S*P (the mean on the
    first P)."""
    key = jax.random.fold_in(state.key, state.iteration)
    k_explore, k_init, k_eval = jax.random.split(key, 3)
    sigma = np.asarray(hp.strategy.sigma)[problem.group]
    eps = np.asarray(jax.random.normal(k_explore, (s, D))) * sigma
    mean = np.asarray(state.strategy.mean, np.float64)
    samples = mean + eps
    drawn = [np.asarray(problem.reset(k, hp.task)) for k in jax.random.split(k_init, p if common else s * p)]
    start_of = (lambda i, j: drawn[j]) if common else (lambda i, j: drawn[i * p + j])
    starts = drawn[:p]
    mean_starts = [np.asarray(problem.reset(k, hp.task)) for k in jax.random.split(k_eval, e)] if e else starts
    c = np.array([0.3, -0.2, 0.1])
    alpha = float(hp.task.alpha)
    r = np.array([[np.exp(-alpha * np.sum((samples[i] - start_of(i, j) - c) ** 2)) / T for j in range(p)]
                  for i in range(s)])
    big_r = r.mean(1)  # each sample's return: the mean over ITS starts
    new_mean = mean + (big_r[:, None] * eps).sum(0) / big_r.sum()  # theta + sum R eps / sum R
    mean_r = np.array([np.exp(-alpha * np.sum((mean - d - c) ** 2)) / T for d in mean_starts])
    return new_mean, r, mean_r


@pytest.mark.parametrize("e,common", [(0, True), (3, True), (0, False)])
def test_iteration_equals_a_plain_reference_of_the_update(e, common):
    problem, _ = toy_problem()
    s, p = 4, 3
    sizes = train.IterationSizes(num_samples=s, num_conditions=p, eval_conditions=e, common_starts=common)
    strategy = power.make(power.Config(sigma=(0.3,), buffer_size=s, reuse_history=False), D, s, group=problem.group)
    hp = train.HyperParams(strategy.default_params(), ToyTask(pos_std=jnp.float32(0.2), alpha=jnp.float32(2.0)))
    chex.clear_trace_counter()
    step = jax.jit(chex.assert_max_traces(train.make_iteration(problem, sizes, strategy), n=1))
    state = train.init_learner(strategy, jnp.zeros(D), jax.random.key(7))
    for _ in range(3):  # three iterations; the second and third call do not trace again
        want_mean, r, mean_r = reference_power_iteration(problem, state, hp, s, p, e, common)
        state, m = step(state, hp)
        np.testing.assert_allclose(np.asarray(state.strategy.mean), want_mean, rtol=2e-5, atol=2e-6)
        np.testing.assert_allclose(float(m.mean_return), r.mean(), rtol=1e-5)
        np.testing.assert_allclose(float(m.max_return), r.max(), rtol=1e-5)
        np.testing.assert_allclose(float(m.mean_policy_return), mean_r.mean(), rtol=1e-5)
        np.testing.assert_allclose(float(m.mean_policy_log_return), np.log(mean_r.mean()), rtol=1e-5, atol=1e-6)
        assert float(m.success_rate) == pytest.approx(np.mean(r > 0.1 / T))
    assert int(state.iteration) == 3


def test_scan_equals_python_loop_and_seeds_are_a_vmap_also_sharded():
    problem, _ = toy_problem()
    sizes = train.IterationSizes(num_samples=5, num_conditions=2)
    strategy = power.make(power.Config(sigma=(0.3,)), D, 5, group=problem.group)
    hp = train.HyperParams(strategy.default_params(), ToyTask(pos_std=jnp.float32(0.2), alpha=jnp.float32(2.0)))
    iteration = train.make_iteration(problem, sizes, strategy)
    state0 = train.init_learner(strategy, jnp.zeros(D), jax.random.key(1))
    looped, hist = train.run_loop(jax.jit(iteration), state0, hp, 6, rollouts_per_iteration=10, log=None)
    scanned, m = jax.jit(lambda st, h: train.run_scan(iteration, st, h, 6))(state0, hp)
    chex.assert_trees_all_equal(scanned.strategy, looped.strategy)
    np.testing.assert_array_equal(np.asarray(m.mean_return), hist["mean_return"])
    # seeds (and a hyper-parameter) as one vmapped program: each member equals its own run
    keys = jax.random.split(jax.random.key(2), 4)
    states = jax.vmap(lambda k: train.init_learner(strategy, jnp.zeros(D), k))(keys)
    hps = jax.tree.map(lambda a: jnp.stack([a, a * 0.5, a, a * 2.0]), hp)
    plain, pm = jax.jit(lambda st, h: train.run_seeds(iteration, st, h, 6, batched_hp=True))(states, hps)
    one, _ = jax.jit(lambda st, h: train.run_scan(iteration, st, h, 6))(
        jax.tree.map(lambda a: a[1], states), jax.tree.map(lambda a: a[1], hps))
    chex.assert_trees_all_close(jax.tree.map(lambda a: a[1], plain.strategy), one.strategy, rtol=1e-6, atol=1e-6)
    assert not np.allclose(np.asarray(plain.strategy.mean[0]), np.asarray(plain.strategy.mean[1]))
    # split over two host devices with shard_map: the same numbers as the plain vmap
    shard = rollout_lib.batch_sharding(2)
    sharded, sm = jax.jit(lambda st, h: train.run_seeds(iteration, st, h, 6, sharding=shard, batched_hp=True))(
        *jax.device_put((states, hps), shard))
    assert len(sharded.strategy.mean.sharding.device_set) == 2
    chex.assert_trees_all_close(sharded.strategy, plain.strategy, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(sm.mean_return), np.asarray(pm.mean_return), rtol=1e-6)


TOY_SETTINGS = {"power": dict(sigma=(0.3,)), "cem": dict(sigma=(0.3,), elite_fraction=0.25, std_add=0.05),
                "cmaes": dict(sigma=(0.3,)), "snes": dict(sigma=(0.3,)), "pibb": dict(sigma=(0.3,)),
                "reinforce": dict(sigma=(0.1,), learning_rate=0.5, optimizer="adam", utility="rank"),
                "enac": dict(sigma=(0.1,), learning_rate=0.5, optimizer="adam", utility="rank", ridge=0.1),
                "rwr": dict(sigma=(0.3,), beta=3.0, utility="rank", adapt_std=True),
                "evosax": dict(sigma=(0.3,), algorithm="SNES")}


@pytest.mark.parametrize("name", list(strategies.REGISTRY))
def test_every_strategy_learns_the_toy_problem_through_the_same_iteration(name):
    problem, c = toy_problem()
    sizes = train.IterationSizes(num_samples=16, num_conditions=2)
    cfg = strategies.config_class(name)(**TOY_SETTINGS[name])
    strategy = strategies.make(cfg, D, 16, group=problem.group)
    hp = train.HyperParams(strategy.default_params(), ToyTask(pos_std=jnp.float32(0.0), alpha=jnp.float32(2.0)))
    state0 = train.init_learner(strategy, jnp.zeros(D), jax.random.key(3))
    final, m = jax.jit(lambda st, h: train.run_scan(train.make_iteration(problem, sizes, strategy), st, h, 30))(
        state0, hp)
    err = float(jnp.linalg.norm(strategy.mean(final.strategy) - c))
    print(f"{name}: |theta - optimum| after 30 iterations of 16 samples: {err:.4f} (start {float(jnp.linalg.norm(c)):.3f})")
    assert err < 0.1
    assert set(strategy.metrics_fields) <= set(train.flat_metrics(jax.tree.map(lambda a: a[-1], m)))


def test_a_strategy_added_without_touching_the_iteration():
    """A new strategy is a Config and a make(); the compiled iteration, checkpoints and metrics need nothing else."""
    import dataclasses
    from typing import ClassVar

    @dataclasses.dataclass(frozen=True)
    class RandomSearchConfig:
        name: ClassVar[str] = "random_search"
        sigma: tuple = (0.2,)

    class RSState(NamedTuple):
        mean: jax.Array
        best: jax.Array

    class RSMetrics(NamedTuple):
        best_fitness: jax.Array

    def make(config, num_dims, num_samples, *, group=None, log_basis=None):
        def tell(state, samples, ev: Evaluation, params):
            i = jnp.argmax(ev.log_ret)
            better = ev.log_ret[i] > state.best
            new = RSState(mean=jnp.where(better, samples[i], state.mean), best=jnp.maximum(state.best, ev.log_ret[i]))
            return new, RSMetrics(new.best)

        from mjx_ballcup.types import Strategy

        return Strategy(name="random_search", num_dims=num_dims, num_samples=num_samples,
                        default_params=lambda: jnp.float32(config.sigma[0]),
                        init=lambda key, theta, params: RSState(theta, jnp.float32(-jnp.inf)),
                        ask=lambda key, st, sigma: (st.mean + sigma * jax.random.normal(key, (num_samples, num_dims)),
                                                    st),
                        tell=tell, mean=lambda st: st.mean, metrics_fields=RSMetrics._fields)

    import types

    module = types.SimpleNamespace(Config=RandomSearchConfig, make=make)
    strategies.REGISTRY["random_search"] = module  # the one registry line
    try:
        problem, c = toy_problem()
        strategy = strategies.make(RandomSearchConfig(), D, 8, group=problem.group)
        hp = train.HyperParams(strategy.default_params(), ToyTask(pos_std=jnp.float32(0.0), alpha=jnp.float32(2.0)))
        state = train.init_learner(strategy, jnp.zeros(D), jax.random.key(0))
        final, m = jax.jit(lambda st, h: train.run_scan(
            train.make_iteration(problem, train.IterationSizes(num_samples=8), strategy), st, h, 20))(state, hp)
        assert float(jnp.linalg.norm(final.strategy.mean - c)) < float(jnp.linalg.norm(c))
        assert np.all(np.diff(np.asarray(m.strategy.best_fitness)) >= 0)
    finally:
        del strategies.REGISTRY["random_search"]


def test_a_signal_during_a_checkpoint_save_is_handled_once_the_step_is_written(tmp_path, monkeypatch):
    """SIGTERM (the CLI raises KeyboardInterrupt for it) sent as orbax starts writing: the step is written whole
    and restores, then the interrupt is raised, once; the handlers in place before are back."""
    import orbax.checkpoint as ocp

    strategy = strategies.make(strategies.config_class("power")(sigma=(0.3,)), D, 4)
    state = train.init_learner(strategy, jnp.ones(D), jax.random.key(3))
    state = state._replace(iteration=jnp.asarray(7, state.iteration.dtype))
    save = ocp.CheckpointManager.save

    def save_interrupted(self, *a, **kw):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)  # the signal is pending: without the deferral it is raised here, before orbax writes
        return save(self, *a, **kw)

    def terminate(signum, frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    monkeypatch.setattr(ocp.CheckpointManager, "save", save_interrupted)
    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
            train.save_checkpoint(str(tmp_path / "ck"), 7, state, {"x": np.arange(3)})
        assert signal.getsignal(signal.SIGTERM) is terminate
    finally:
        signal.signal(signal.SIGTERM, previous)
    step, back, metrics = train.load_checkpoint(str(tmp_path / "ck"), state, log=None)
    assert step == 7
    chex.assert_trees_all_equal(back.strategy, state.strategy)
    np.testing.assert_array_equal(metrics["x"], np.arange(3))


def test_a_signal_during_a_checkpoint_restore_is_handled_once_the_step_is_read(tmp_path, monkeypatch):
    """SIGTERM sent as orbax starts reading a step: the restore completes, then the interrupt is raised, once,
    and the handler in place before is back."""
    import orbax.checkpoint as ocp

    strategy = strategies.make(strategies.config_class("power")(sigma=(0.3,)), D, 4)
    state = train.init_learner(strategy, jnp.ones(D), jax.random.key(3))
    train.save_checkpoint(str(tmp_path / "ck"), 5, state, {"x": np.arange(2)})
    restore, read = ocp.CheckpointManager.restore, []

    def restore_interrupted(self, *a, **kw):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)  # the signal is pending: without the deferral it is raised here, inside the restore
        read.append(restore(self, *a, **kw))
        return read[-1]

    def terminate(signum, frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    monkeypatch.setattr(ocp.CheckpointManager, "restore", restore_interrupted)
    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
            train.load_checkpoint(str(tmp_path / "ck"), state, log=None)
        assert len(read) == 1 and signal.getsignal(signal.SIGTERM) is terminate
    finally:
        signal.signal(signal.SIGTERM, previous)


# power and cem in the README's test command; every other registered strategy in the long set (-m slow)
@pytest.mark.parametrize("name", [n if n in ("power", "cem") else pytest.param(n, marks=pytest.mark.slow)
                                  for n in strategies.REGISTRY])
def test_resume_matches_an_uninterrupted_run_bit_for_bit_and_checkpoint_errors(name, tmp_path):
    problem, _ = toy_problem()
    sizes = train.IterationSizes(num_samples=4, num_conditions=2)
    strategy = strategies.make(strategies.config_class(name)(sigma=(0.3,)), D, 4, group=problem.group)
    hp = train.HyperParams(strategy.default_params(), ToyTask(pos_std=jnp.float32(0.2), alpha=jnp.float32(2.0)))
    step = jax.jit(train.make_iteration(problem, sizes, strategy))
    state0 = train.init_learner(strategy, jnp.zeros(D), jax.random.key(3))
    full, hist_full = train.run_loop(step, state0, hp, 4, rollouts_per_iteration=8, log=None)
    ck = str(tmp_path / "ck")
    train.run_loop(step, state0, hp, 4, rollouts_per_iteration=8, checkpoint_dir=ck, checkpoint_every=2,
                   max_iterations=2, log=None)  # interrupted after 2
    resumed, hist = train.run_loop(step, state0, hp, 4, rollouts_per_iteration=8, checkpoint_dir=ck,
                                   checkpoint_every=2, resume=True, log=None)
    chex.assert_trees_all_equal(resumed.strategy, full.strategy)
    for k in hist_full:
        if k != "wall_s":  # measured seconds
            np.testing.assert_array_equal(hist[k], hist_full[k])
    # errors: nothing there, another shape, corrupt files
    with pytest.raises(train.CheckpointError, match="nothing to resume"):
        train.load_checkpoint(str(tmp_path / "none"), state0)
    other = train.init_learner(strategies.make(strategies.config_class(name)(sigma=(0.3,)), 5, 4), jnp.zeros(5),
                               jax.random.key(0))
    with pytest.raises(train.CheckpointError, match="does not fit"):
        train.load_checkpoint(ck, other)
    # a newest checkpoint cut off mid-write: resume falls back to the older one, says so, ends the same
    for root, _, files in os.walk(os.path.join(ck, "4")):
        for f in files:
            path = os.path.join(root, f)
            with open(path, "r+b") as fh:
                fh.truncate(os.path.getsize(path) // 2)
    said = []
    again, _ = train.run_loop(step, state0, hp, 4, rollouts_per_iteration=8, checkpoint_dir=ck, checkpoint_every=0,
                              resume=True, log=said.append)
    chex.assert_trees_all_equal(again.strategy, full.strategy)
    warning = [m for m in said if m.startswith("warning")]
    assert len(warning) == 1 and "checkpoint 4" in warning[0] and "newest intact checkpoint, 2" in warning[0], said
    assert len(warning[0]) < 800  # named, not a TensorStore dump
    assert any("resumed from iteration 2" in m for m in said)
    # the broken newer checkpoint is gone (orbax would save no step up to it), the intact one stays
    assert sorted(os.listdir(ck)) == ["2"]
    for root, _, files in os.walk(ck):  # corrupt every stored file
        for f in files:
            with open(os.path.join(root, f), "wb") as fh:
                fh.write(b"\x00garbage")
    with pytest.raises(train.NoIntactCheckpoint, match="checkpoint 2 is corrupt or unreadable"):
        train.load_checkpoint(ck, state0)


def test_cem_update_on_hand_made_numbers():
    strategy = cem.make(cem.Config(sigma=(1.0,), elite_fraction=0.5, smoothing=0.5, std_add=0.1), 2, 4)
    params = strategy.default_params()
    state = strategy.init(jax.random.key(0), jnp.array([1.0, -1.0]), params)
    samples = jnp.array([[0.0, 0.0], [2.0, 2.0], [4.0, 0.0], [9.0, 9.0]])
    fitness = jnp.array([3.0, 1.0, 2.0, -jnp.inf])  # elite: samples 0 and 2
    new, m = strategy.tell(state, samples, Evaluation(fitness, jnp.zeros((4, 1, 1))), params)
    elite = np.array([[0.0, 0.0], [4.0, 0.0]])
    np.testing.assert_allclose(np.asarray(new.mean), 0.5 * np.array([1.0, -1.0]) + 0.5 * elite.mean(0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(new.std), 0.5 * 1.0 + 0.5 * (elite.std(0) + 0.1), rtol=1e-6)
    assert float(m.best_fitness) == 3.0 and np.allclose(np.asarray(new.best_theta), [0.0, 0.0])
    assert float(m.elite_fitness) == pytest.approx(2.5)
    # a group with std 0 stays frozen
    frozen = cem.make(cem.Config(sigma=(1.0, 0.0)), 2, 4, group=np.array([0, 1]))
    st = frozen.init(jax.random.key(0), jnp.zeros(2), frozen.default_params())
    xs, _ = frozen.ask(jax.random.key(1), st, frozen.default_params())
    assert np.all(np.asarray(xs)[:, 1] == 0)


def test_iteration_sizes_validation():
    with pytest.raises(ValueError, match="num_samples"):
        train.IterationSizes(num_samples=0)
    problem, _ = toy_problem()
    with pytest.raises(ValueError, match="samples"):
        train.make_iteration(problem, train.IterationSizes(num_samples=3), power.make(power.Config(), D, 4))


@pytest.mark.parametrize("name", list(strategies.REGISTRY))
def test_a_program_made_for_other_traced_numbers_gives_the_same_run(name):
    """run_phase reuses one compiled step for configs with the same strategies.program_key: the strategy made from
    config A, given config B's params, must run exactly as the strategy made from B (no number of the Config
    captured outside its Params)."""
    import dataclasses

    problem, _ = toy_problem()
    cls = strategies.config_class(name)
    a = cls(**TOY_SETTINGS[name])
    traced = set(strategies.module(name).Params._fields) - {"sigma"}
    b = dataclasses.replace(a, sigma=tuple(0.5 * s for s in a.sigma),
                            **{f: 0.5 * getattr(a, f) for f in traced if hasattr(a, f)})
    assert strategies.program_key(a) == strategies.program_key(b) and a != b
    sizes = train.IterationSizes(num_samples=8, num_conditions=2)
    st_a, st_b = (strategies.make(c, D, 8, group=problem.group, log_basis=problem.log_basis) for c in (a, b))
    hp = train.HyperParams(st_b.default_params(), ToyTask(pos_std=jnp.float32(0.1), alpha=jnp.float32(2.0)))
    runs = []
    for st in (st_a, st_b):
        state = train.init_learner(st, jnp.zeros(D), jax.random.key(1), hp.strategy)
        runs.append(jax.jit(lambda s, h, st=st: train.run_scan(train.make_iteration(problem, sizes, st), s, h, 3))(
            state, hp)[0])
    chex.assert_trees_all_equal(runs[0].strategy, runs[1].strategy)
