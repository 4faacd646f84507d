"""A phase's noise scale as a range (LOW, HIGH): each training start's scale drawn uniformly between them; the
starts of one scale are those of a phase without a range, start for start."""

import jax
import numpy as np
import pytest

from mjx_ballcup import build, cli
from mjx_ballcup import config as config_lib
from mjx_ballcup import demonstration as demo_lib
from mjx_ballcup import env as env_lib


def test_each_start_draws_its_share_of_the_top_scale_uniformly_and_keeps_its_offsets(env):
    task, n = env_lib.noise(8.0), 4000
    keys = jax.random.split(jax.random.key(3), n)
    spread = jax.vmap(lambda k: build.spread_noise(task, k, 0.25))(keys)
    share = np.asarray(spread.pos_std) / float(task.pos_std)
    np.testing.assert_allclose(np.asarray(spread.vel_std) / float(task.vel_std), share, rtol=1e-6)
    assert share.min() >= 0.25 - 1e-6 and share.max() <= 1 + 1e-6
    assert abs(share.mean() - 0.625) < 4 * 0.75 / np.sqrt(12 * n)  # uniform on [0.25, 1]: mean and quartiles
    for q, at in ((0.25, 0.4375), (0.5, 0.625), (0.75, 0.8125)):
        assert abs((share < at).mean() - q) < 0.03
    # the share is folded into the start's key: its offsets are the top scale's, times its share
    top = jax.vmap(lambda k: env_lib.ball_offsets(k, task))(keys[:64])
    got = jax.vmap(env_lib.ball_offsets)(keys[:64], jax.tree.map(lambda a: a[:64], spread))
    for g, t in zip(got, top, strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(t) * share[:64, None], rtol=1e-5, atol=1e-9)


def test_the_phase_draws_its_range_and_one_scale_draws_as_before(env):
    cfg = config_lib.default_config()
    coupled = build.coupled_config(cfg)
    weights, prim = build.imitate(coupled, demo_lib.load(cfg.task.demonstration))
    phase = config_lib.override(cfg, {"phase_b.noise_scale": (2.0, 8.0)}).phase_b
    assert phase.noise_range == (2.0, 8.0) and build.noise_low(phase) == 0.25
    assert build.noise_low(cfg.phase_b) == 1.0 and build.noise_low(config_lib.PhaseConfig()) == 1.0  # 4x; 0 (nominal)
    task = env_lib.noise(phase.noise_range[1])  # what hyper_params gives the phase: its top scale
    ball = slice(env.ball_qpos, env.ball_qpos + 3)
    for low, want in ((0.25, lambda k: build.start(env, k, build.spread_noise(task, k, 0.25))),
                      (1.0, lambda k: env_lib.reset(k, env, task))):
        problem, _, _ = build.make_problem(env, coupled, prim, weights, cfg.rollout, noise_low=low)
        for i in range(3):
            k = jax.random.key(i)
            np.testing.assert_array_equal(np.asarray(problem.reset(k, task).qpos[ball]),
                                          np.asarray(want(k).qpos[ball]))
    spread = build.make_problem(env, coupled, prim, weights, cfg.rollout, noise_low=0.25)[0].reset
    one = build.make_problem(env, coupled, prim, weights, cfg.rollout)[0].reset
    assert not np.array_equal(np.asarray(spread(jax.random.key(0), task).qpos[ball]),
                              np.asarray(one(jax.random.key(0), task).qpos[ball]))


@pytest.mark.parametrize("value", [(8.0, 2.0), (-1.0, 2.0), (1.0, 2.0, 3.0), (float("nan"), 1.0)])
def test_a_range_that_is_not_low_high_is_named(value):
    with pytest.raises(config_lib.ConfigError, match="noise_scale must be a number >= 0, or two"):
        config_lib.PhaseConfig(noise_scale=value)


def test_a_range_round_trips_and_one_number_given_as_a_list_is_that_number():
    cfg = config_lib.override(config_lib.default_config(), {"phase_b.noise_scale": [0, 8]})
    assert cfg.phase_b.noise_scale == (0.0, 8.0)
    assert config_lib.from_dict(config_lib.Config, config_lib.to_dict(cfg)) == cfg
    assert config_lib.override(cfg, {"phase_b.noise_scale": [4]}).phase_b.noise_scale == 4.0
    assert env_lib.describe_noise((0.0, 8.0)) == "x0-8 per start (up to 0.08 m, 0.8 m/s)"


def test_the_learn_flag_takes_one_scale_or_a_range():
    parse = lambda *flags: cli.config_from_args(cli.build_parser().parse_args(["learn", "--out", "x", *flags]))
    assert parse("--phase-b.noise-scale", "2", "8").phase_b.noise_scale == (2.0, 8.0)
    assert parse("--phase-b.noise-scale", "6").phase_b.noise_scale == 6.0
    with pytest.raises(config_lib.ConfigError, match="LOW <= HIGH"):
        parse("--phase-b.noise-scale", "8", "2")


def test_the_step_env_asks_for_one_scale_where_the_phase_has_a_range():
    from mjx_ballcup import stepenv

    cfg = config_lib.override(config_lib.default_config(), {"phase_b.noise_scale": (0.0, 8.0)})
    with pytest.raises(ValueError, match="give its noise_scale"):
        stepenv.make_env(cfg)
    assert stepenv.make_env(cfg, noise_scale=8.0).action_size == 3
