"""The camera and the tracker (mjx_ballcup.perception) against a NumPy loop written from their description, exact
cases by hand, and the perceived task end to end (config, rollout, evaluation)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_ballcup import build, perception
from mjx_ballcup import config as config_lib
from mjx_ballcup.types import EffectorTarget, Policy

DT = 0.01


def _path(steps=60):
    """A ball path in 3D at the control steps (smooth, with a bend)."""
    t = np.arange(steps) * DT
    return np.stack([0.3 * np.sin(4 * t), 0.1 * t ** 2, -0.2 * np.cos(3 * t)], axis=1).astype(np.float32)


def _run(path, p: perception.PerceptionParams, key):
    """What the policy sees at every control step: (positions, velocities), through perception.wrap."""
    seen = []

    def inner_step(state, obs, params):
        seen.append(obs)
        return state, EffectorTarget(obs[0], obs[1], obs[1])

    pol = perception.wrap(Policy(init_fn=lambda params, obs: (), step_fn=inner_step), DT,
                          lambda o: (o[0], o[1]), lambda o, pos, vel: (pos, vel))
    params = perception.Sensed((), perception.Camera(p, key))
    v0 = jnp.asarray((path[1] - path[0]) / DT)

    def step(state, pos):
        state, target = pol.step_fn(state, (pos, jnp.zeros(3)), params)
        return state, (target.pos, target.vel)

    state = pol.init_fn(params, (jnp.asarray(path[0]), v0))
    _, (pos, vel) = jax.lax.scan(step, state, jnp.asarray(path))
    return np.asarray(pos), np.asarray(vel), np.asarray(v0)


def _reference(path, p, key, v0):
    """The camera and the alpha-beta tracker as the module docstring states them, in float64 NumPy (the frames'
    random draws taken from perception's own stream, the one thing shared)."""
    latency, period, alpha, beta = float(p.latency), float(p.frame_period), float(p.alpha), float(p.beta)

    def true_at(t):  # linear between control steps
        j = min(int(np.floor(t / DT)), len(path) - 2)
        f = t / DT - j
        return (1 - f) * path[j].astype(float) + f * path[j + 1].astype(float)

    def draws(n):
        noise, lost = perception._frame_draws(key, jnp.int32(n), p)
        return np.asarray(noise, float), bool(lost)

    pos = path[0].astype(float) + draws(0)[0]
    vel, last_n, last_t = v0.astype(float), 0, 0.0
    out_p, out_v = [], []
    for k in range(len(path)):
        t = k * DT
        n = int(np.floor((t - latency) / period + 1e-4))
        if n > last_n:
            noise, lost = draws(n)
            last_n = n
            if not lost:
                tn = n * period
                z = true_at(tn) + noise
                dt = tn - last_t
                pred = pos + vel * dt
                pos, vel, last_t = pred + alpha * (z - pred), vel + beta / dt * (z - pred), tn
        out_p.append(pos.copy())
        out_v.append(vel.copy())
    return np.array(out_p), np.array(out_v)


@pytest.mark.parametrize("p", [
    perception.PerceptionParams(latency=0.025, noise=0.002, frame_period=1 / 60, drop=0.3),
    perception.PerceptionParams(latency=0.043, noise=0.0, frame_period=1 / 30, drop=0.0, alpha=0.6, beta=0.3),
    perception.PerceptionParams(latency=0.0, noise=0.005, frame_period=DT, drop=0.1, alpha=0.8, beta=0.5),
])
def test_camera_and_tracker_equal_a_plain_numpy_loop(p):
    path, key = _path(), jax.random.key_data(jax.random.key(3))
    pos, vel, v0 = _run(path, p, key)
    want_p, want_v = _reference(path, p, key, v0)
    np.testing.assert_allclose(pos, want_p, atol=2e-5)
    np.testing.assert_allclose(vel, want_v, rtol=2e-3, atol=2e-3)


def test_a_latency_of_whole_steps_delays_the_exact_positions():
    """No noise, a frame each control step, 30 ms: the policy sees the position of 3 steps before (the start
    before that), and the finite difference of the frames as the velocity."""
    path, key = _path(), jax.random.key_data(jax.random.key(0))
    pos, vel, v0 = _run(path, perception.PerceptionParams(latency=0.03, frame_period=DT), key)
    np.testing.assert_allclose(pos[3:], path[:-3], atol=1e-6)
    np.testing.assert_allclose(pos[:3], np.broadcast_to(path[0], (3, 3)), atol=1e-6)
    np.testing.assert_allclose(vel[4:], (path[1:-3] - path[:-4]) / DT, rtol=1e-3, atol=1e-3)


def test_sample_and_hold_and_lost_frames():
    """At 25 Hz the estimate changes only every 4 control steps; with every frame lost it never changes."""
    path, key = _path(), jax.random.key_data(jax.random.key(1))
    pos, _, _ = _run(path, perception.PerceptionParams(frame_period=0.04), key)
    changed = np.flatnonzero(np.any(np.diff(pos, axis=0) != 0, axis=1)) + 1
    np.testing.assert_array_equal(changed, np.arange(4, len(path), 4))
    pos, vel, v0 = _run(path, perception.PerceptionParams(frame_period=DT, drop=1.0), key)
    assert np.all(pos == path[0]) and np.all(vel == v0)


def test_the_noise_is_the_rollouts_own():
    """Two rollouts' keys give other noise, the same key the same; the noise's spread is the std asked for."""
    path = _path(200)
    p = perception.PerceptionParams(noise=0.002, frame_period=DT)
    a, _, _ = _run(path, p, jax.random.key_data(jax.random.key(5)))
    b, _, _ = _run(path, p, jax.random.key_data(jax.random.key(5)))
    c, _, _ = _run(path, p, jax.random.key_data(jax.random.key(6)))
    assert np.array_equal(a, b) and not np.allclose(a, c)
    err = (a[1:] - path[1:]).ravel()
    assert 0.0017 < err.std() < 0.0023 and abs(err.mean()) < 3e-4


def test_perception_settings_in_the_config():
    cfg = config_lib.default_config()
    assert not cfg.task.perceived and cfg.perception_params() is None
    cfg = config_lib.override(cfg, {"task.latency": 0.02, "task.camera_rate": 60.0, "task.tracker": (0.5, 0.2)})
    p = cfg.perception_params()
    assert cfg.task.perceived and p.latency == 0.02 and p.frame_period == pytest.approx(1 / 60)
    assert (p.noise, p.drop, p.alpha, p.beta) == (0.0, 0.0, 0.5, 0.2)
    assert config_lib.override(config_lib.default_config(), {"task.latency": 0.0}).perception_params().frame_period \
        == DT  # a camera at the control rate
    for change, words in [({"task.latency": 0.5}, "task.latency must be in"),
                          ({"task.ball_noise": -1e-3}, "task.ball_noise must be in"),
                          ({"task.camera_rate": 200.0}, "faster than the control rate"),
                          ({"task.camera_rate": 1.0}, "task.camera_rate must be in"),
                          ({"task.frame_drop": 1.0}, "task.frame_drop must be in"),
                          ({"task.tracker": (0.5,)}, "two numbers"),
                          ({"task.tracker": (1.5, 0.5)}, "0 < alpha <= 1")]:
        with pytest.raises(config_lib.ConfigError, match=words):
            config_lib.override(config_lib.default_config(), change)


def test_a_perceived_rollout_records_the_true_ball():
    """The recorded trajectory (the reward's input) is the simulator's ball, whatever the camera shows; with a
    perfect camera at the control rate the outcome of the shipped policy is the unperceived one's at the nominal
    start (the tracker's finite-difference velocity is all that differs)."""
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import policyfile

    env = env_lib.load()
    coupled, params, _ = policyfile.load_policy("robust_learned")
    rcfg = config_lib.default_config().rollout
    key = jax.random.key(11)
    task = env_lib.noise(2.0, perception=perception.PerceptionParams(latency=0.03, noise=0.003, frame_period=1 / 30))
    plain = jax.jit(build.policy_rollout(env, coupled, rcfg, "c"))
    seen = jax.jit(build.policy_rollout(env, coupled, rcfg, "c", perceived=True))
    start = build.start(env, key, task, perceived=True)
    traj_p, _ = seen(params, start)
    traj, _ = plain(params, build.start(env, key, task))
    # the same start; the first step's ball is the true one in both (the camera changes what the policy does)
    np.testing.assert_allclose(traj_p.ball_pos[0], traj.ball_pos[0], atol=1e-6)
    assert not np.allclose(traj_p.cup_pos, traj.cup_pos, atol=1e-4)  # a 30 Hz, 30 ms camera changes the motion
    ideal = env_lib.noise(0.0, perception=perception.PerceptionParams(frame_period=DT))
    t_ideal, _ = seen(params, build.start(env, key, ideal, perceived=True))
    t_plain, _ = plain(params, build.start(env, key, ideal))
    assert bool(env_lib.signals(env, t_ideal).success) == bool(env_lib.signals(env, t_plain).success)
    np.testing.assert_allclose(t_ideal.ball_pos, t_plain.ball_pos, atol=0.02)


@pytest.mark.slow  # compiles two evaluators and measures three times (about 20 s): the long set
def test_a_policy_under_conditions_measures_only_what_is_missing(tmp_path):
    """conditions.run: the rows equal evaluate's own on the same starts; a rerun with a condition and a level more
    measures only those; a condition name given other settings is refused; the report regenerates from the rows."""
    from mjx_ballcup import cli, conditions, evaluation, store

    out = str(tmp_path / "c")
    conds = {"ideal": {}, "latency 30 ms": {"task.latency": 0.03}}
    kw = dict(policy="robust_learned", couplings=("tuned_pd", "learned"), num=8, log=None, backend="c")
    t = conditions.run(out, conditions=conds, levels=(4.0,), **kw)
    assert [c["name"] for c in t["conditions"]] == ["ideal", "latency 30 ms"] and len(t["cells"]) == 4
    want = evaluation.evaluate("robust_learned", noise_scales=(4.0,), num=8, couplings=("tuned_pd", "learned"),
                               backend="c", task=config_lib.TaskConfig(latency=0.03), log=None)
    got = {c["coupling"]: c["successes"] for c in t["cells"] if c["condition"] == "latency 30 ms"}
    assert got == {r["coupling"]: r["successes"] for r in want}
    n_rows = len(store.Store.read(out).rows())
    t2 = conditions.run(out, conditions=conds | {"noise 5 mm": {"task.ball_noise": 0.005}}, levels=(4.0, 2.0), **kw)
    rows = store.Store.read(out).rows()
    assert len(rows) == n_rows + 2 * 2 + 2 * 2  # level 2 for the two old conditions, both levels for the new one
    assert [r for r in rows[:n_rows]] == store.Store.read(out).rows()[:n_rows]  # the old rows untouched
    assert len(t2["cells"]) == 12 and t2["levels"] == [2.0, 4.0]
    with pytest.raises(store.StoreError, match="changes"):
        conditions.run(out, conditions={"ideal": {"task.latency": 0.01}}, levels=(4.0,), **kw)
    with pytest.raises(config_lib.ConfigError, match="task settings only"):
        conditions.run(out, conditions={"x": {"phase_b.samples": 3}}, levels=(4.0,), **kw)
    before = {f: open(f"{out}/{f}", "rb").read() for f in ("table.json", "report.md")}
    assert cli.main(["report", out]) == 0
    assert {f: open(f"{out}/{f}", "rb").read() for f in before} == before
    md = before["report.md"].decode()
    assert "| latency 30 ms | latency 0.03 |" in md and (tmp_path / "c" / "conditions.png").exists() is False


def test_conditions_are_reported_by_kind_then_value():
    """A condition measured later lands beside its kind, in the order of its setting's value."""
    from mjx_ballcup.conditions import _ordered

    c = [dict(name=n, changes=ch) for n, ch in [
        ("sim", {}), ("l0", {"task.latency": 0.0}), ("l10", {"task.latency": 0.01}), ("n1", {"task.ball_noise": 1e-3}),
        ("all", {"task.latency": 0.02, "task.ball_noise": 2e-3}), ("l2", {"task.latency": 0.002}),
        ("n10", {"task.ball_noise": 0.01})]]
    assert [x["name"] for x in _ordered(c)] == ["sim", "l0", "l2", "l10", "n1", "n10", "all"]


def test_the_named_conditions_are_valid_task_settings_with_distinct_folder_names():
    """mjx_ballcup.conditions.NAMED (the perception study's and the per-factor studies' conditions): every one a
    valid task config, each a distinct folder name; the preset's parts add up to the preset."""
    from mjx_ballcup import conditions

    for changes in conditions.NAMED.values():
        conditions.task_config(changes, 0.01, "c")  # refused if not a task setting or out of its limits
    slugs = [conditions.slug(n) for n in conditions.NAMED]
    assert len(set(slugs)) == len(slugs) and all(s.replace("_", "").isalnum() for s in slugs)
    assert conditions.slug("drop 2 %") == "drop_2_pc" and conditions.slug("latency 20 ms") == "latency_20_ms"
    assert conditions.REALISTIC | conditions.MODEL == conditions.PRESET
    assert conditions.PRESET == {f"task.{k}": v for k, v in config_lib.REALISTIC.items()}



def test_reports_quote_the_commands_as_typed():
    """A command with an argument of several words is written so that pasting it runs it again (a condition's
    name has spaces): both the sweep's report and the conditions' report."""
    from mjx_ballcup import conditions, report

    inv = [dict(command=["experiments/factors.py", "--conditions", "latency 20 ms", "camera 30 Hz"])]
    typed = "`factors.py --conditions 'latency 20 ms' 'camera 30 Hz'`"
    assert report._footer(dict(cells=[]), inv)[-1] == f"- {typed}"
    row = dict(condition="latency 20 ms", changes={"task.latency": 0.02}, coupling="learned", level=4.0, num=10,
               successes=9, success_rate=0.9, ci95=[0.6, 0.98], diverged=0, test_seed=1)
    fixed = dict(study="s", policy="p", sha256="0" * 16, backend="c", horizon=200)
    inv = [dict(command=["python", *inv[0]["command"]])]
    md = conditions.markdown(conditions.table(fixed, [row]), inv)
    assert md.rstrip().splitlines()[-1] == f"- `python experiments/{typed[1:]}"
