"""The evosax adapter (``--phase-b.strategy.name evosax:NAME``): step after step evosax's own ask/tell loop on
the same keys (to float32 rounding of two compiled programs), frozen groups kept, bad names refused; a tiny ``learn``
with it runs, checkpoints and resumes bit for bit (the long set)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_ballcup import config as config_lib
from mjx_ballcup import strategies
from mjx_ballcup.strategies import evosax_es
from mjx_ballcup.types import Evaluation

THETA0 = np.array([0.3, -0.2, 0.1, 0.0, 0.4, 7.0], np.float32)
GROUP = np.array([0, 0, 0, 0, 0, 1])


def loss(theta):  # an ellipsoid over the five searched parameters, optimum at THETA0[:5] + 1
    return np.sum((np.linspace(1.0, 4.0, 5) * (theta[:, :5] - THETA0[:5] - 1.0)) ** 2, axis=1)


@pytest.mark.parametrize("algorithm", ["SNES", "CMA_ES"])
def test_the_adapter_is_evosaxs_own_loop_on_the_same_keys(algorithm):
    from evosax import algorithms

    s0, lam = 0.5, 8
    st = strategies.make(evosax_es.Config(algorithm=algorithm, sigma=(s0, 0.0)), 6, lam, group=GROUP)
    params = st.default_params()
    key0 = jax.random.key(0)
    state = st.init(key0, jnp.asarray(THETA0), params)
    es = getattr(algorithms, algorithm)(population_size=lam, solution=jnp.zeros(5))
    k_es, k_tell = jax.random.split(key0)
    ref = es.init(k_es, jnp.zeros(5), es.default_params)
    ask, tell = jax.jit(st.ask), jax.jit(st.tell)
    first = None
    for it in range(15):
        k = jax.random.key(100 + it)
        samples, state = ask(k, state, params)
        x_ref, ref = es.ask(k, ref, es.default_params)
        theta = np.asarray(samples)
        np.testing.assert_array_equal(theta[:, 5], 7.0)  # the frozen group stays
        np.testing.assert_allclose(np.asarray(state.asked), np.asarray(x_ref), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(theta[:, :5], THETA0[:5] + s0 * np.asarray(x_ref), rtol=1e-5, atol=1e-5)
        f = loss(theta).astype(np.float32)
        first = f.mean() if first is None else first
        state, m = tell(state, samples, Evaluation(jnp.asarray(-f), jnp.zeros((lam, 1, 1))), params)
        ref, _ = es.tell(jax.random.fold_in(k_tell, it), x_ref, jnp.asarray(f), ref, es.default_params)
        np.testing.assert_allclose(np.asarray(state.es.mean), np.asarray(ref.mean), rtol=1e-5, atol=1e-5,
                                   err_msg=f"mean, iteration {it}")
        assert float(m.best_fitness) == pytest.approx(-loss(np.asarray(state.best_theta)[None])[0], rel=1e-5)
    assert loss(np.asarray(st.mean(state))[None])[0] < 0.1 * first  # and it descends


def test_a_broken_rollout_counts_below_the_worst():
    np.testing.assert_allclose(np.asarray(evosax_es._to_minimise(jnp.array([-1.0, -jnp.inf, -3.0]))), [1.0, 4.0, 3.0])
    np.testing.assert_allclose(np.asarray(evosax_es._to_minimise(jnp.array([-jnp.inf, -jnp.inf]))), [1.0, 1.0])


def test_names_in_the_config_and_bad_ones_refused():
    cfg = config_lib.override(config_lib.default_config(), {"phase_b.strategy.name": "evosax:CMA_ES"})
    s = cfg.phase_b.strategy
    assert (s.name, s.algorithm, s.sigma) == ("evosax", "CMA_ES", config_lib.default_config().phase_b.strategy.sigma)
    back = config_lib.from_dict(config_lib.Config, config_lib.to_dict(cfg))
    assert back.phase_b.strategy == s
    assert strategies.program_key(s) != strategies.program_key(evosax_es.Config(sigma=s.sigma))  # SNES: another
    for name, message in [("evosax:GA", "not an evosax algorithm"), ("evosax:SimpleGA", "population-based"),
                          ("cem:SNES", "only evosax takes an algorithm")]:
        with pytest.raises(config_lib.ConfigError, match=message):
            config_lib.override(config_lib.default_config(), {"phase_b.strategy.name": name})


def test_without_evosax_every_command_builds_and_evosax_says_it_is_missing(monkeypatch):
    """evosax is an optional extra: without it the CLI (whose flags build every strategy's default config) works,
    and asking for an evosax algorithm names the missing package."""
    import sys

    from mjx_ballcup import cli

    monkeypatch.setitem(sys.modules, "evosax", None)  # import evosax -> ImportError
    assert not evosax_es.installed()
    cli.build_parser().parse_args(["evaluate", "--policy", "robust_learned", "--out", "x"])
    cfg = evosax_es.Config(algorithm="CMA_ES")
    with pytest.raises(ValueError, match="the evosax package is not installed"):
        strategies.make(cfg, 6, 4, group=GROUP)


@pytest.mark.slow
def test_a_tiny_learn_with_evosax_runs_checkpoints_and_resumes_bit_for_bit(tmp_path, capsys, cut_run):
    from mjx_ballcup import cli

    tiny = ["--seeds", "1", "--phase-a.iterations", "2", "--phase-b.iterations", "2", "--phase-b.samples", "4",
            "--phase-b.conditions", "2", "--evaluation.num", "4", "--evaluation.noise-scales", "1",
            "--phase-b.strategy.name", "evosax:SNES", "--checkpoint-every", "1"]
    out = tmp_path / "run"
    assert cli.main(["learn", "--out", str(out)] + tiny) == 0
    cfg = config_lib.load(str(out / "config.json"))
    assert (cfg.phase_b.strategy.name, cfg.phase_b.strategy.algorithm) == ("evosax", "SNES")
    header = (out / "phase_b" / "metrics.csv").read_text().splitlines()[0]
    assert "best_fitness" in header and "finite_update" in header
    cut = cut_run(out, tmp_path / "cut")
    capsys.readouterr()
    assert cli.main(["learn", "--out", str(cut), "--resume"] + tiny) == 0
    assert "resumed from iteration 1" in capsys.readouterr().out
    a, b = np.load(out / "phase_b" / "policy.npz"), np.load(cut / "phase_b" / "policy.npz")
    for k in a.files:
        if "." in k:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(a["weights.kappa"], np.load(out / "phase_a" / "policy.npz")["weights.kappa"])


def test_building_the_cli_leaves_jax_uninitialised():
    """The default config (built by every command's flags) does not import evosax's algorithms, whose import
    initialises jax's backend before setup_host_devices could ask for the devices of --host-devices."""
    import subprocess
    import sys

    code = ("from mjx_ballcup import cli, _xla; cli.build_parser(); "
            "assert not _xla.backend_initialised(), 'jax initialised by building the CLI'")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
