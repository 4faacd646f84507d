"""Every strategy against an independent reference on hand-made numbers (CMA-ES against Hansen's ``purecma`` and
SNES against evosax's, step after step on the same samples; the others against their formulas written out in
NumPy) and on two toy problems, a quadratic and a shifted Rosenbrock, with a stated tolerance after a stated number
of iterations."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_ballcup import strategies
from mjx_ballcup.strategies import cmaes, enac, pibb, reinforce, rwr, snes
from mjx_ballcup.types import Evaluation


def _ev(f):
    f = jnp.asarray(f, jnp.float32)
    return Evaluation(log_ret=f, log_rewards=jnp.zeros((f.shape[0], 1, 1)))


# the step-after-step checks against a reference implementation: n = 5 searched parameters and a sixth frozen, the
# searched ones started at THETA0_REF[:5] with std S0_REF, on a rotated ellipsoid with its optimum at THETA0_REF[:5] + 1
N_REF, S0_REF = 5, 0.5
THETA0_REF = np.array([0.3, -0.2, 0.1, 0.0, 0.4, 7.0], np.float32)


def _reference_setup(module, lam, decades, rot_seed):
    """(strategy, params, state, loss): ``module``'s strategy with the sixth parameter frozen, and the ellipsoid loss
    (axes scaled 1 .. 10**decades, rotated by a random orthogonal matrix) of a batch of parameter vectors."""
    st = module.make(module.Config(sigma=(S0_REF, 0.0)), 6, lam, group=np.array([0, 0, 0, 0, 0, 1]))
    params = st.default_params()
    state = st.init(jax.random.key(0), jnp.asarray(THETA0_REF), params)
    rot = np.linalg.qr(np.random.default_rng(rot_seed).normal(size=(N_REF, N_REF)))[0]
    scales = 10.0 ** np.linspace(0, decades, N_REF)

    def loss(theta):
        return np.sum((scales * ((theta[:, :N_REF] - THETA0_REF[:N_REF] - 1.0) @ rot.T)) ** 2, axis=1)
    return st, params, state, loss


def test_cmaes_equals_purecma_step_after_step():
    """n = 5 searched parameters (a sixth frozen), lambda = 8, 12 iterations on a rotated ellipsoid: ask/tell of ours,
    the same samples and fitness values told to purecma (eigen decomposition every iteration)."""
    from cma.more_algorithms import purecma as pcma  # pycma, a dev dependency (pyproject.toml)
    n, lam, s0, theta0 = N_REF, 8, S0_REF, THETA0_REF
    st, params, state, loss = _reference_setup(cmaes, lam, decades=1.5, rot_seed=0)
    ref = pcma.CMAES(n * [0.0], 1.0, popsize=lam)
    ref.params.lazy_gap_evals = 0

    ask, tell = jax.jit(st.ask), jax.jit(st.tell)
    for it in range(12):
        samples, state = ask(jax.random.key(it + 1), state, params)
        xs = np.asarray(samples, np.float64)
        assert np.all(xs[:, 5] == 7.0)  # frozen
        f = loss(xs)
        state, m = tell(state, samples, _ev(-f), params)
        ref.ask()  # its eigen decomposition of the current C (the samples it draws are not used)
        ref.tell([list((x[:n] - theta0[:n]) / s0) for x in xs], list(f))
        np.testing.assert_allclose(np.asarray(state.mean), ref.xmean, rtol=2e-4, atol=2e-5, err_msg=f"mean, it {it}")
        np.testing.assert_allclose(float(state.step), ref.sigma, rtol=2e-4, err_msg=f"sigma, it {it}")
        np.testing.assert_allclose(np.asarray(state.cov), np.array(ref.C, np.float64), rtol=2e-3, atol=2e-5,
                                   err_msg=f"C, it {it}")
        np.testing.assert_allclose(np.asarray(state.path_s), ref.ps, rtol=2e-3, atol=2e-5)
        np.testing.assert_allclose(np.asarray(state.path_c), ref.pc, rtol=2e-3, atol=2e-5)
    assert float(m.best_fitness) == pytest.approx(-ref.best.f, rel=1e-5)
    np.testing.assert_allclose(np.asarray(st.mean(state))[:n], theta0[:n] + s0 * np.asarray(ref.xmean), rtol=1e-4)


# one tell of each of the other strategies on hand-made numbers: S = 4 samples in D = 2, theta0 = (1, -1), s0 = 0.5
THETA0 = np.array([1.0, -1.0])
S0 = 0.5
Z = np.array([[0.5, -1.0], [1.5, 0.25], [-1.0, 2.0], [0.0, -0.5]])  # normalised draws of the samples
LOG_RET = np.array([-0.2, -1.5, -0.7, -3.0])


def _tell(module, config):
    st = module.make(config, 2, 4)
    params = st.default_params()
    state = st.init(jax.random.key(0), jnp.asarray(THETA0, jnp.float32), params)
    samples = jnp.asarray(THETA0 + S0 * Z, jnp.float32)
    new, m = st.tell(state, samples, _ev(LOG_RET), params)
    return st, new, m


def test_snes_on_hand_made_numbers():
    st, new, _ = _tell(snes, snes.Config(sigma=(S0,), lr_mean=1.0, lr_std=0.3))
    rank = np.array([1, 3, 2, 4])  # best first
    raw = np.maximum(0, np.log(4 / 2 + 1) - np.log(rank))
    u = raw / raw.sum() - 1 / 4
    np.testing.assert_allclose(np.asarray(new.mean), u @ Z, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(new.std), np.exp(0.5 * 0.3 * (u @ (Z**2 - 1))), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(st.mean(new)), THETA0 + S0 * (u @ Z), rtol=1e-5)
    default = snes.make(snes.Config(sigma=(S0,)), 2, 4).default_params()
    assert float(default.lr_std) == pytest.approx((3 + math.log(2)) / (5 * math.sqrt(2)))


def test_snes_equals_evosax_step_after_step():
    """n = 5 searched parameters (a sixth frozen), 8 samples, 20 iterations on a rotated ellipsoid: ours ask/tell, and
    evosax's SNES (0.3, a dev dependency: its log-rank weights, lr_std (3 + log n) / (5 sqrt n), mean step 1) told
    the same samples (in the normalised coordinates) and the loss as its fitness (it minimises)."""
    from evosax.algorithms import SNES  # evosax, a dev dependency (pyproject.toml)
    n, lam, s0, theta0 = N_REF, 8, S0_REF, THETA0_REF
    st, params, state, loss = _reference_setup(snes, lam, decades=1.0, rot_seed=1)
    es = SNES(population_size=lam, solution=jnp.zeros(n))
    ref_params = es.default_params
    ref = es.init(jax.random.key(0), jnp.zeros(n), ref_params)
    assert float(ref_params.lr_std_init) == pytest.approx(float(params.lr_std))

    ask, tell, ref_tell = jax.jit(st.ask), jax.jit(st.tell), jax.jit(es.tell)
    key = jax.random.key(3)
    first = None
    for it in range(20):
        key, k = jax.random.split(key)
        samples, state = ask(k, state, params)
        theta = np.asarray(samples)
        np.testing.assert_array_equal(theta[:, n], theta0[n])  # the frozen one stays
        f = loss(theta).astype(np.float32)
        first = f.mean() if first is None else first
        state, _ = tell(state, samples, _ev(-f), params)
        ref, _ = ref_tell(k, jnp.asarray((theta[:, :n] - theta0[:n]) / s0), jnp.asarray(f), ref, ref_params)
        np.testing.assert_allclose(np.asarray(state.mean), np.asarray(ref.mean), rtol=1e-4, atol=1e-5,
                                   err_msg=f"mean, iteration {it}")
        np.testing.assert_allclose(np.asarray(state.std), np.asarray(ref.std), rtol=1e-4, err_msg=f"std, {it}")
    assert loss(np.asarray(st.mean(state))[None])[0] < 0.05 * first  # and it does descend


def test_pibb_on_hand_made_numbers():
    _, new, m = _tell(pibb, pibb.Config(sigma=(S0,), eliteness=10.0, cov_rate=0.5, std_floor=0.05))
    cost = -LOG_RET
    p = np.exp(-10 * (cost - cost.min()) / (cost.max() - cost.min()))
    p /= p.sum()
    mean = p @ Z
    var = 0.5 * 1.0 + 0.5 * (p @ Z**2)  # spread around the old mean (0)
    np.testing.assert_allclose(np.asarray(new.mean), mean, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(new.std), np.sqrt(var), rtol=1e-5)
    assert float(m.weight_ess) == pytest.approx(1 / np.sum(p**2), rel=1e-5)
    # a zero return (log R = -inf) gets weight 0
    assert float(pibb.probabilities(jnp.array([0.0, -jnp.inf, -1.0]), 10.0)[1]) == 0.0


def test_reinforce_on_hand_made_numbers():
    r = np.exp(LOG_RET)
    b = (Z**2 * r[:, None]).sum(0) / (Z**2).sum(0)
    g = ((r[:, None] - b) * Z).mean(0)
    _, new, m = _tell(reinforce, reinforce.Config(sigma=(S0,), learning_rate=0.7))
    np.testing.assert_allclose(np.asarray(new.mean), 0.7 * g, rtol=1e-5, atol=1e-7)
    assert float(m.gradient_norm) == pytest.approx(np.linalg.norm(g), rel=1e-5)
    _, new, _ = _tell(reinforce, reinforce.Config(sigma=(S0,), learning_rate=0.7, baseline="mean", utility="rank"))
    u = np.array([0.5, -1 / 6, 1 / 6, -0.5])  # centered ranks, best +0.5
    np.testing.assert_allclose(np.asarray(new.mean), 0.7 * ((u - u.mean())[:, None] * Z).mean(0), rtol=1e-5, atol=1e-7)
    # adam: the first step is lr * sign(g) (optax's bias-corrected moments, eps aside)
    _, new, _ = _tell(reinforce, reinforce.Config(sigma=(S0,), learning_rate=0.1, optimizer="adam"))
    np.testing.assert_allclose(np.asarray(new.mean), 0.1 * np.sign(g), rtol=1e-4)


def test_enac_on_hand_made_numbers():
    r = np.exp(LOG_RET)
    phi = np.concatenate([Z, np.ones((4, 1))], axis=1)
    w = np.linalg.lstsq(phi, r, rcond=None)[0][:2]  # 4 equations, 3 unknowns: least squares
    _, new, _ = _tell(enac, enac.Config(sigma=(S0,), learning_rate=0.5))
    np.testing.assert_allclose(np.asarray(new.mean), 0.5 * w, rtol=1e-4, atol=1e-6)
    lam = 0.3  # ridge on w only: the normal equations with lam * S on w's diagonal
    reg = np.diag([lam * 4, lam * 4, 0.0])
    w_r = np.linalg.solve(phi.T @ phi + reg, phi.T @ r)[:2]
    _, new, _ = _tell(enac, enac.Config(sigma=(S0,), learning_rate=0.5, ridge=lam))
    np.testing.assert_allclose(np.asarray(new.mean), 0.5 * w_r, rtol=1e-4, atol=1e-6)
    # fewer samples than parameters: the minimum-norm solution
    z = jnp.asarray(Z[:2])
    wm = np.asarray(enac.natural_gradient(z, jnp.asarray(r[:2], jnp.float32), 0.0))
    full = np.linalg.pinv(np.concatenate([Z[:2], np.ones((2, 1))], axis=1)) @ r[:2]
    np.testing.assert_allclose(wm, full[:2], rtol=1e-4, atol=1e-6)


def test_rwr_on_hand_made_numbers():
    r = np.exp(LOG_RET)
    u = np.exp(20 * r) / np.exp(20 * r).sum()
    _, new, _ = _tell(rwr, rwr.Config(sigma=(S0,), beta=20.0))
    np.testing.assert_allclose(np.asarray(new.mean), u @ Z, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(new.std), 1.0)
    _, new, _ = _tell(rwr, rwr.Config(sigma=(S0,), beta=20.0, adapt_std=True, std_floor=0.05))
    np.testing.assert_allclose(np.asarray(new.std), np.maximum(np.sqrt(u @ (Z - u @ Z) ** 2), 0.05), rtol=1e-5)


def test_frozen_groups_and_bad_settings():
    for name in strategies.REGISTRY:
        cfg = strategies.config_class(name)(sigma=(0.5, 0.0))
        st = strategies.make(cfg, 3, 6, group=np.array([0, 1, 0]))
        params = st.default_params()
        state = st.init(jax.random.key(0), jnp.array([1.0, 2.0, 3.0]), params)
        xs, state = st.ask(jax.random.key(1), state, params)
        assert np.all(np.asarray(xs)[:, 1] == 2.0), name
        state, _ = st.tell(state, xs, _ev(-jnp.arange(6.0)), params)
        assert float(st.mean(state)[1]) == 2.0, name
    with pytest.raises(ValueError, match="at least one sigma"):
        cmaes.Config(sigma=(0.0, 0.0))
    with pytest.raises(ValueError, match="utility"):
        reinforce.Config(utility="advantage")
    with pytest.raises(ValueError, match="optimizer"):
        enac.Config(optimizer="lbfgs")
    with pytest.raises(ValueError, match="at least 2 samples"):
        snes.make(snes.Config(), 3, 1)
    with pytest.raises(ValueError, match="no sigma"):
        pibb.make(pibb.Config(sigma=(1.0,)), 3, 4, group=np.array([0, 1, 0]))


# ------------------------------------------------------------------------------------------------- toy problems
def quadratic(x):  # D = 10, optimum at c, the axes scaled 1 .. 3
    c = jnp.linspace(-0.5, 0.5, 10)
    return jnp.sum((jnp.linspace(1.0, 3.0, 10) * (x - c)) ** 2)


SHIFT = jnp.array([0.4, -0.3, 0.2, 0.5])


def rosenbrock(x):  # D = 4, shifted so that the optimum is at SHIFT (f = 0 there)
    y = x - SHIFT + 1.0
    return jnp.sum(100.0 * (y[1:] - y[:-1] ** 2) ** 2 + (1.0 - y[:-1]) ** 2)


# per strategy: settings, samples per iteration, iterations, then the bounds on the median over 3 seeds of
# |theta - optimum| on the quadratic and of f(theta) on the Rosenbrock (f = 170 at the start, 0 at the optimum);
# fitness log R = -f. Each bound is about twice the median measured (jax 0.10.2, CPU): CMA-ES solves both to float32
# precision; the diagonal methods crawl along Rosenbrock's curved valley; RWR's reward-weighted std collapses early
# (the EM step's known premature convergence), hence its looser bounds.
TOY = {
    "power": (dict(sigma=(0.3,), adapt_variance=True, sigma_floor=0.01, buffer_size=5), 16, 400, 0.05, 0.15),
    "cem": (dict(sigma=(0.3,), elite_fraction=0.25, std_add=0.02), 16, 400, 0.06, 0.06),
    "cmaes": (dict(sigma=(0.3,)), 16, 400, 1e-4, 1e-6),
    "snes": (dict(sigma=(0.3,)), 16, 400, 1e-3, 0.1),
    "pibb": (dict(sigma=(0.3,), std_floor=0.0, cov_rate=0.5), 16, 400, 1e-3, 0.2),
    "reinforce": (dict(sigma=(0.05,), learning_rate=0.05, optimizer="adam", utility="rank"), 16, 400, 0.05, 0.2),
    "enac": (dict(sigma=(0.05,), learning_rate=0.05, optimizer="adam", utility="rank", ridge=0.1), 16, 400, 0.05, 0.2),
    "rwr": (dict(sigma=(0.3,), beta=3.0, utility="rank", adapt_std=True, std_floor=0.0), 16, 400, 0.3, 0.3),
    "evosax": (dict(sigma=(0.3,), algorithm="CMA_ES"), 16, 400, 1e-8, 1e-6),  # evosax's CMA-ES through the adapter
}


def _solve(name, fn, dims, seeds=3):
    settings, s, iters = TOY[name][:3]
    st = strategies.make(strategies.config_class(name)(**settings), dims, s)
    params = st.default_params()

    def one(key):
        state = st.init(key, jnp.zeros(dims), params)

        def body(state, k):
            xs, state = st.ask(k, state, params)
            state, _ = st.tell(state, xs, _ev(-jax.vmap(fn)(xs)), params)
            return state, None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, iters))
        return st.mean(state)

    return jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(7), seeds))


@pytest.mark.slow  # two programs per strategy (about 8 s each here): the long set
@pytest.mark.parametrize("name", list(TOY))
def test_every_strategy_solves_the_quadratic_and_the_shifted_rosenbrock(name):
    assert set(TOY) == set(strategies.REGISTRY)
    *_, tol_q, tol_r = TOY[name]
    c = jnp.linspace(-0.5, 0.5, 10)
    err_q = float(np.median(np.linalg.norm(np.asarray(_solve(name, quadratic, 10)) - np.asarray(c), axis=1)))
    f_r = float(np.median(jax.vmap(rosenbrock)(_solve(name, rosenbrock, 4))))
    print(f"{name}: |theta - optimum| on the quadratic {err_q:.2e} (start {float(jnp.linalg.norm(c)):.2f}), "
          f"f on the Rosenbrock {f_r:.2e} (start {float(rosenbrock(jnp.zeros(4))):.0f})")
    assert err_q < tol_q and f_r < tol_r
