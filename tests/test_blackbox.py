"""The task as an objective: flat parameters in, returns and successes out, under jax.jit; the same numbers as the
evaluator on the same starts; an evosax strategy's ask/tell loop over it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_ballcup as mb
from mjx_ballcup import config as config_lib

pytestmark = pytest.mark.xdist_group("pipeline")  # the evaluator's programs of the pipeline tests


@pytest.fixture(scope="module")
def obj():
    return mb.objective(mb.default_config(), noise_scale=1.0)


def test_the_objective_is_the_evaluator_on_the_same_starts(obj):
    assert obj.initial.shape == (obj.dim,) and obj.dim == 91 * 3 + 2 * 11 * 3 * 3
    assert np.all(obj.scale[obj.group == 0] == 0) and np.all(obj.scale[obj.group == 1] == 300.0)
    ret, success = jax.jit(obj.evaluate)(jnp.tile(obj.initial, (8, 1)), jax.random.key(20261219))
    assert ret.shape == success.shape == (8,)
    rows = mb.evaluate((obj.coupled, obj.policy(obj.initial)), noise_scales=(1.0,), num=8, seed=20261219,
                       couplings=("learned",), log=None)
    assert int(np.sum(success)) == rows[0]["successes"]  # the tuned PD it starts from, on the same 8 starts
    assert float(np.mean(ret)) == pytest.approx(rows[0]["mean_return"], rel=1e-5)
    with pytest.raises(ValueError, match=f"thetas must be \\(B, {obj.dim}\\)"):
        obj(jnp.zeros((2, 3)), jax.random.key(0))


@pytest.mark.slow  # in the long set: the README's test command stays within 5 minutes
def test_an_evosax_strategy_searches_it(obj):
    from evosax.algorithms import SNES  # a dev dependency

    mask = obj.scale > 0
    n = int(mask.sum())
    f = jax.jit(lambda z, key: obj(jnp.tile(obj.initial, (z.shape[0], 1)).at[:, mask].add(obj.scale[mask] * z), key))
    es = SNES(population_size=4, solution=jnp.zeros(n))
    params = es.default_params
    key = jax.random.key(0)
    state = es.init(key, jnp.zeros(n), params)
    for _ in range(2):
        key, k_ask, k_eval, k_tell = jax.random.split(key, 4)
        z, state = es.ask(k_ask, state, params)
        ret, success = f(z, k_eval)
        state, _ = es.tell(k_tell, z, -ret, state, params)  # evosax minimises
        assert ret.shape == (4,) and np.all(np.isfinite(np.asarray(ret)))
    assert state.mean.shape == (n,)


def test_bad_phase():
    with pytest.raises(ValueError, match="phase must be"):
        mb.objective(config_lib.default_config(), phase="c")
