"""The split physics step, the OSC law in closed loop, and batched rollouts."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_ballcup import env as env_lib
from mjx_ballcup import osc
from mjx_ballcup import rollout as rollout_lib
from mjx_ballcup.physics import mjx as mjx_physics

mjx = mjx_physics.mjx

HORIZON = 100  # 1 s at 100 Hz


@pytest.fixture(scope="session")
def circle_batch(env):
    """A batch of 4 closed-loop rollouts of a 10 cm (diameter) vertical circle in 1 s (and smaller ones)."""
    cfg = rollout_lib.RolloutConfig(horizon=HORIZON)
    ro = env_lib.make_rollout(env, env_lib.circle_policy(env, radius=0.05, period=1.0), cfg, backend="mjx")
    fn = jax.jit(lambda p, d: rollout_lib.batch_rollout(ro, p, d))
    keys = jax.random.split(jax.random.key(3), 4)
    data = jax.vmap(lambda k: env_lib.reset(k, env))(keys)
    data = data.replace(qpos=data.qpos.at[0].set(env.mjx_data0.qpos), qvel=data.qvel.at[0].set(env.mjx_data0.qvel))
    radii = jnp.array([1.0, 1.0, 0.5, 1.2])
    return fn, radii, data, ro


@pytest.mark.slow  # two programs of its own (about 17 s here); every rollout runs the split step, checked against
# C MuJoCo and the NumPy reference in the README's test command (test_env, test_reference)
def test_split_step_equals_mjx_step(env):
    m = env.mjx_model
    d0 = env_lib.reset(jax.random.key(0), env, env_lib.TaskParams(pos_std=0.05, vel_std=0.5))
    d0 = d0.replace(ctrl=jnp.array([3.0, -2.0, 1.0, 4.0, 0.5, -0.5, 0.2]))
    a = jax.jit(lambda d: mjx.step(m, d))(d0)
    b = jax.jit(lambda d: mjx_physics.finish_step(m, mjx_physics.position_velocity_stage(m, d)))(d0)
    np.testing.assert_array_equal(np.asarray(a.qpos), np.asarray(b.qpos))
    np.testing.assert_array_equal(np.asarray(a.qvel), np.asarray(b.qvel))


@pytest.mark.slow  # the circle program (about 50 s to compile here), shared with the two tests below: the long set;
# the OSC law is held against MuJoCo's Jacobians and mass matrix and the closed loop against the NumPy / C MuJoCo
# reference in the README's test command (test_env, test_reference)
def test_osc_tracks_a_circle_with_the_cup_upright(env, circle_batch):
    fn, radii, data, _ = circle_batch
    traj, _ = fn(radii, data)
    target = np.asarray(traj.target_pos[0])
    cup = np.asarray(traj.cup_pos[0])
    err = np.linalg.norm(target - cup, axis=1)
    tilt = np.degrees(np.arccos(np.clip(np.asarray(traj.cup_rot[0])[:, 2, 2], -1, 1)))
    print(f"10 cm circle in 1 s: tracking error RMS {1e3 * np.sqrt(np.mean(err**2)):.2f} mm, "
          f"max {1e3 * err.max():.2f} mm; cup tilt max {tilt.max():.2f} deg")
    # the path really is a circle of 5 cm radius
    assert np.ptp(cup[:, 0]) > 0.09 and np.ptp(cup[:, 2]) > 0.09
    assert np.sqrt(np.mean(err**2)) < 2e-3 and err.max() < 5e-3
    assert tilt.max() < 2.0
    tau = np.asarray(traj.torque[0])
    assert np.all(np.abs(tau) <= env.torque_limit + 1e-5)


@pytest.mark.slow  # the circle program (above)
def test_nan_member_does_not_contaminate_the_batch(env, circle_batch):
    fn, radii, data, _ = circle_batch
    clean, _ = fn(radii, data)
    bad_data = data.replace(qvel=data.qvel.at[1, 8].set(jnp.nan))
    dirty, _ = fn(radii, bad_data)
    for field in ("cup_pos", "ball_pos", "torque"):
        a, b = np.asarray(getattr(clean, field)), np.asarray(getattr(dirty, field))
        np.testing.assert_array_equal(a[[0, 2, 3]], b[[0, 2, 3]])
    sig = jax.vmap(lambda t: env_lib.signals(env, t))(dirty)
    assert bool(sig.diverged[1]) and float(sig.ret[1]) == 0.0 and not bool(sig.success[1])
    assert not bool(sig.diverged[0]) and not bool(sig.diverged[2]) and not bool(sig.diverged[3])
    # different parameters and initial conditions give different rollouts
    assert not np.allclose(np.asarray(clean.cup_pos[0]), np.asarray(clean.cup_pos[2]))


def test_rollout_config_validation(env):
    with pytest.raises(ValueError, match="multiple of the model's timestep"):
        env_lib.make_rollout(env, env_lib.hold_policy(env), rollout_lib.RolloutConfig(control_dt=0.003))
    with pytest.raises(ValueError, match="horizon"):
        rollout_lib.RolloutConfig(horizon=1)


def test_orientation_error_is_zero_when_aligned_and_signed(env):
    r = jnp.eye(3)
    np.testing.assert_allclose(osc.orientation_error(r, r), 0.0, atol=1e-7)
    a = 0.1  # rotate by a about x: the error points back along -x
    rx = jnp.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    e = np.asarray(osc.orientation_error(rx, r))
    assert e[0] < 0 and abs(e[0] + np.sin(a)) < 1e-6 and abs(e[1]) < 1e-7 and abs(e[2]) < 1e-7


@pytest.mark.slow  # its own sharded, chunked program (about 50 s to compile here); the long set runs it
def test_sharded_and_chunked_batch_equals_the_plain_vmap(env, circle_batch):
    assert len(jax.devices()) >= 2  # conftest asks XLA for two host devices
    fn, radii, data, ro = circle_batch
    plain, _ = fn(radii, data)  # the plain vmap
    single = lambda p, d: ro(p, d)[0].ball_pos
    shard = rollout_lib.batch_sharding(2)
    sharded = jax.jit(lambda p, d: rollout_lib.map_batch(single, p, d, sharding=shard, chunk_size=1))(
        *jax.device_put((radii, data), shard))  # 2 per device, as a lax.map over chunks of 1
    assert len(sharded.sharding.device_set) == 2
    chex.assert_trees_all_close(np.asarray(sharded), np.asarray(plain.ball_pos), atol=1e-6)
    with pytest.raises(ValueError, match="does not split"):
        rollout_lib.map_batch(single, radii[:3], jax.tree.map(lambda a: a[:3], data), sharding=shard)


def test_the_rollout_engine_knows_no_task_and_only_the_physics_module_touches_mjx_internals():
    import ast
    import pathlib

    root = pathlib.Path(env_lib.__file__).parent

    def imports(path):
        tree = ast.parse(path.read_text())
        names = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                names.add(node.module or "")
                names |= {f"{node.module}.{a.name}" for a in node.names}
        return names

    ro = imports(root / "rollout.py")
    assert not any(n.startswith(("mjx_ballcup.env", "mjx_ballcup.coupling", "mjx_ballcup.dmp", "mujoco")) for n in ro)
    private = {p.relative_to(root).as_posix() for p in root.rglob("*.py") if any(
        n.startswith("mujoco.mjx._src") for n in imports(p))}
    assert private == {"physics/mjx.py"}
    assert not any(n.startswith("mjx_ballcup.rollout") for n in imports(root / "coupling.py"))


def test_map_batch_guards_against_the_jax_39103_cpu_miscompile():
    """jax 0.10.2 on the CPU miscomputes a jitted vmap of a matrix-vector product followed by a reduction at large
    batch (jax issue 39103: float32 from 32769 rows). The rollout engine never vmaps more than ``chunk_size``
    (default 256) instances at once: wider batches run as a lax.map over vmapped chunks, which the issue's own
    reproducer shows computes correctly where the plain vmap does not."""
    from mjx_ballcup import config as config_lib

    assert config_lib.PhaseConfig().chunk_size <= 256 and 256 < 16385
    n = 32769
    i = jnp.arange(n, dtype=jnp.float32)
    x = jnp.stack((i, jnp.zeros_like(i), jnp.zeros_like(i)), axis=1)
    m = jnp.eye(3, dtype=jnp.float32)
    single = lambda row: jnp.sum((m @ row) ** 2)
    ref = np.arange(n, dtype=np.float64) ** 2
    guarded = np.asarray(jax.jit(lambda x: rollout_lib.map_batch(single, x, chunk_size=256))(x))
    np.testing.assert_allclose(guarded, ref, rtol=2e-7)
    plain = np.asarray(jax.jit(jax.vmap(single))(x))
    err = lambda y: np.max(np.abs(y - ref) / np.maximum(ref, 1))  # noqa: E731
    print(f"jax {jax.__version__}: the plain vmap's largest relative error {err(plain):.1e} (the miscompile where it "
          f"is not ~1e-7), map_batch's {err(guarded):.1e}")


@pytest.mark.slow  # 2 x 1024 rollouts and two programs (about 3 min here): the long set
def test_a_batch_of_1024_rollouts_equals_the_same_starts_in_small_chunks(env):
    """The largest batch the benchmarks use, split over the host devices and chunked at 256, against the same starts
    run 8 at a time: the same outcome and return for every start (jax issue 39103 guard, at the engine's scale)."""
    from mjx_ballcup import evaluation, policyfile

    coupled, params, _ = policyfile.load_policy(policyfile.shipped("robust_learned"))
    cfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt)
    keys = jax.random.split(jax.random.key(5), 1024)
    task = env_lib.noise(3.0)
    big = evaluation.make_evaluator(env, coupled, cfg, sharding=rollout_lib.sharding_for(1024), chunk_size=256,
                                    backend="mjx")
    small = evaluation.make_evaluator(env, coupled, cfg, sharding=None, chunk_size=8, backend="mjx")
    a = jax.device_get(big(params, keys, task))
    b = jax.device_get(jax.jit(lambda k: jax.lax.map(lambda kk: small(params, kk, task), k.reshape(128, 8)))(keys))
    b = jax.tree.map(lambda v: v.reshape((1024,) + v.shape[2:]), b)
    same = int(np.sum(a.success == b.success))
    close = np.isclose(a.ret, b.ret, rtol=1e-3, atol=1e-6)
    print(f"1024 starts at 3x: success {a.success.mean():.3f} and {b.success.mean():.3f}; same outcome for {same}, "
          f"return within 1e-3 for {int(close.sum())}")
    # two differently batched programs round differently, and a grazing catch can flip (1 of 6,000 in the C replay of
    # docs/robustness.md); a miscompiled reduction would change far more
    assert same >= 1019 and close.sum() >= 1000
