"""The C MuJoCo backend (mjx_ballcup.physics.c) inside the compiled rollout: its kinematics against C MuJoCo's own
functions, its two engines (the native FFI step and the Python host) against each other bit for bit, the engine's
choice and its failures, MuJoCo's timers off without a changed number, an unstable simulation reported as diverged
by both, a MuJoCo error raised by both; in the long set determinism whatever the batch or the devices, the
one-device guard, the pipeline resumed bit for bit. (Its closed loop against the NumPy/C reference loop and
against the MJX backend: tests/test_reference.py.)"""

import json
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_ballcup import _xla, cli, reference
from mjx_ballcup import env as env_lib
from mjx_ballcup import rollout as rollout_lib
from mjx_ballcup.physics import c as c_physics


def test_c_kinematics_match_mujocos_own_functions(env):
    """J, Jdot qdot, M and the bias forces the law reads (formed in JAX from cdof, cvel, CSR M) against
    mj_jacSite, mj_jacDot, mj_fullM at a moving state (arm swinging, ball flying)."""
    m = env.mj_model
    phys = c_physics.make(m, env.mjx_model, env.timestep, 0.01, site=env.cup_site, body=env.cup_body, num_arm_dofs=7)
    rng = np.random.default_rng(0)
    d0 = env.mjx_data0.replace(qvel=jnp.asarray(rng.normal(0, 1.0, m.nv), jnp.float32),
                               qpos=env.mjx_data0.qpos.at[:7].add(jnp.asarray(rng.normal(0, 0.3, 7), jnp.float32)))
    cd = jax.jit(phys.init)(d0)
    kin = jax.jit(phys.kinematics)(cd)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = np.asarray(d0.qpos, np.float64), np.asarray(d0.qvel, np.float64)
    mujoco.mj_step1(m, d)
    ref = reference.arm_kinematics_c(env, m, d)
    want = {k: ref[k] for k in ("jac", "jdot_qdot", "mass", "bias", "pos", "rot")}
    for k, v in want.items():
        got = np.asarray(getattr(kin, k))
        scale = np.abs(v).max()
        assert np.abs(v).max() > 0, k
        np.testing.assert_allclose(got, v, rtol=0, atol=2e-6 * max(scale, 1.0), err_msg=k)
    assert np.abs(want["jdot_qdot"]).max() > 0.1  # the state moves: Jdot qdot is not trivially zero
    np.testing.assert_array_equal(c_physics.dense_index(m)[:7, :7] >= 0, np.ones((7, 7), bool))


@pytest.mark.slow
def test_c_physics_is_exact_per_instance_whatever_the_batch_and_the_devices(env):
    """An instance's C physics depends on its own state and torques only: the same bits whether it is stepped alone,
    in a batch of 8, or in shards of 4 on two devices. (The JAX side may round differently under another batch
    shape, as any XLA program; this holds the physics, where the results' float64 lives.)"""
    phys = c_physics.make(env.mj_model, env.mjx_model, env.timestep, 0.01, site=env.cup_site, body=env.cup_body,
                          num_arm_dofs=7)
    keys = jax.random.split(jax.random.key(5), 8)
    d0 = jax.vmap(lambda k: env_lib.reset(k, env, env_lib.noise(4.0)))(keys)
    tau = jnp.asarray(np.random.default_rng(1).normal(0, 5.0, (8, 7)), jnp.float32)

    def ten_steps(d, u):
        d = phys.init(d)
        for k in range(10):
            d = phys.advance(d, d, u * (1 + 0.1 * k))
        return d.bits

    batched = np.asarray(jax.jit(jax.vmap(ten_steps))(d0, tau))
    alone = np.stack([np.asarray(jax.jit(ten_steps)(jax.tree.map(lambda x, i=i: x[i], d0), tau[i])) for i in (0, 5)])
    np.testing.assert_array_equal(batched[[0, 5]], alone)
    assert len(jax.devices()) >= 2
    shard = rollout_lib.batch_sharding(2)
    sharded = jax.jit(lambda d, u: rollout_lib.map_batch(ten_steps, d, u, sharding=shard))(
        *jax.device_put((d0, tau), shard))
    np.testing.assert_array_equal(np.asarray(sharded), batched)
    assert np.unique(batched, axis=0).shape[0] == 8  # eight different starts, eight different states


def _c_rollout(env, policy, cfg, engine):
    return env_lib.make_rollout(env, policy, cfg, backend="c", c_engine=engine)


@pytest.mark.parametrize("engine", ["ffi", "python"])
def test_an_unstable_c_simulation_is_reported_as_diverged(env, engine):
    """C MuJoCo resets a simulation with a bad qvel and goes on silently; the backend returns NaN for it instead,
    with either engine, and the instance beside it in the batch is untouched; a good start later in the same slot
    steps normally."""
    ro = _c_rollout(env, env_lib.hold_policy(env), rollout_lib.RolloutConfig(horizon=5), engine)
    run = jax.jit(jax.vmap(ro, in_axes=(None, 0)))
    d0 = env.mjx_data0
    pair = jax.tree.map(lambda a, b: jnp.stack([a, b]), d0.replace(qvel=d0.qvel.at[env.ball_dof].set(1e11)), d0)
    traj, last = run(jnp.zeros(3), pair)
    sig = jax.vmap(lambda t: env_lib.signals(env, t))(traj)
    assert np.asarray(sig.diverged).tolist() == [True, False]
    assert np.isnan(np.asarray(last.qpos[0])).all() and np.isfinite(np.asarray(traj.ball_pos[1])).all()
    traj, _ = run(jnp.zeros(3), jax.tree.map(lambda a: jnp.stack([a, a]), d0))
    assert not np.asarray(jax.vmap(lambda t: env_lib.signals(env, t))(traj).diverged).any()


@pytest.mark.slow  # in the long set: the README's test command stays within 5 minutes
def test_the_native_step_equals_the_python_host_bit_for_bit(env):
    """The native FFI engine against the Python host (``mujoco.batch``), the learned coupling over 2 s at 4x the
    training noise (the arm swinging, the ball in flight and caught): the same trajectories and final states bit for
    bit, on a batch of 6, then on other starts in the same slots (every row set afresh), and under a second vmap axis
    (2 x 3)."""
    from mjx_ballcup import coupling, policyfile

    coupled, params, _ = policyfile.load_policy(policyfile.shipped("robust_learned"))
    policy = coupling.make_policy(coupled, env_lib.external_variable)
    cfg = rollout_lib.RolloutConfig()
    runs = {}
    for e in ("ffi", "python"):
        ro = _c_rollout(env, policy, cfg, e)
        runs[e] = jax.jit(jax.vmap(lambda d, ro=ro: ro(params, d)))
    caught = 0
    for seed in (11, 12):
        d0 = jax.vmap(lambda k: env_lib.reset(k, env, env_lib.noise(4.0)))(jax.random.split(jax.random.key(seed), 6))
        (ta, la), (tb, lb) = (runs[e](d0) for e in ("ffi", "python"))
        for x, y in zip(jax.tree.leaves((ta, la)), jax.tree.leaves((tb, lb)), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        caught += int(np.asarray(jax.vmap(lambda t: env_lib.signals(env, t))(ta).success).sum())
    assert caught > 0  # balls land in the cup: the contacts act over the last part of the rollouts
    two = jax.tree.map(lambda a: a.reshape((2, 3) + a.shape[1:]), d0)
    nested = jax.jit(jax.vmap(runs["ffi"]))(two)
    np.testing.assert_array_equal(np.asarray(nested[1].bits).reshape(6, -1), np.asarray(la.bits))


def test_mujocos_timers_are_off_and_change_no_number(env, monkeypatch):
    """Building the C physics takes away the timer callback the mujoco wheel installs (MuJoCo's timers stop
    accumulating: an mj_step adds no duration); with it put back the same closed loop (the native engine, 2 s at 4x
    the noise, the ball caught) gives the same trajectories and final states bit for bit; with
    $MJX_BALLCUP_MUJOCO_TIMERS=1 the callback stays."""
    from mjx_ballcup import coupling, policyfile

    coupled, params, _ = policyfile.load_policy(policyfile.shipped("robust_learned"))
    ro = _c_rollout(env, coupling.make_policy(coupled, env_lib.external_variable), rollout_lib.RolloutConfig(), "ffi")
    run = jax.jit(jax.vmap(lambda d: ro(params, d)))
    d0 = jax.vmap(lambda k: env_lib.reset(k, env, env_lib.noise(4.0)))(jax.random.split(jax.random.key(11), 6))
    m = env.mj_model
    d = mujoco.MjData(m)

    def timed():
        before = d.timer[int(mujoco.mjtTimer.mjTIMER_STEP)].duration
        mujoco.mj_step(m, d)
        return d.timer[int(mujoco.mjtTimer.mjTIMER_STEP)].duration > before

    assert c_physics.quiet_timers() and not timed()
    traj, final = run(d0)
    c_physics.restore_timers()
    try:
        assert timed()  # the wheel's callback is back
        monkeypatch.setenv(c_physics.TIMERS_ENV, "1")
        assert not c_physics.quiet_timers() and timed()
        timed_run = jax.tree.leaves(run(d0))
    finally:
        monkeypatch.delenv(c_physics.TIMERS_ENV)
        assert c_physics.quiet_timers()
    assert int(np.asarray(jax.vmap(lambda t: env_lib.signals(env, t))(traj).success).sum()) > 0
    for x, y in zip(jax.tree.leaves((traj, final)), timed_run, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("engine", ["ffi", "python"])
def test_a_mujoco_error_in_a_step_is_raised_not_fatal(env, engine, tmp_path):
    """A MuJoCo error inside a step (here the arena too small for the contacts of a ball dropped into the cup) comes
    back as an exception naming it, from either engine; the process goes on (MuJoCo's own handler would end it on
    the native engine's threads)."""
    xml = (env_lib.resources.files("mjx_ballcup") / "assets" / env_lib.DEFAULT_XML).read_text()
    assert '<size memory="1M"/>' in xml
    path = tmp_path / "small_arena.xml"
    path.write_text(xml.replace('<size memory="1M"/>', '<size memory="6K"/>'))
    small = env_lib.load(str(path))
    ro = _c_rollout(small, env_lib.hold_policy(small), rollout_lib.RolloutConfig(horizon=60), engine)
    d = mujoco.MjData(small.mj_model)
    mujoco.mj_forward(small.mj_model, d)
    drop = d.site_xpos[small.cup_site] + np.array([0.0, 0.0, 0.02])
    d0 = small.mjx_data0.replace(qpos=small.mjx_data0.qpos.at[small.ball_dof:small.ball_dof + 3].set(
        jnp.asarray(drop, jnp.float32)))
    with pytest.raises(Exception, match="out of memory"):
        jax.block_until_ready(jax.jit(ro)(jnp.zeros(3), d0))
    traj, _ = jax.jit(ro)(jnp.zeros(3), small.mjx_data0)  # the hanging ball needs no contacts: it steps
    assert np.isfinite(np.asarray(traj.ball_pos)).all()


def test_the_native_step_names_its_model_by_content(env):
    """A compiled program names its model by a hash of the model's content (the same in every process, so a program
    from the persistent cache finds this process's copy); a key no model holds is an error naming it."""
    from mjx_ballcup.physics import c_ffi

    key = c_ffi.register_model(env.mj_model)
    assert key == c_ffi.model_key(env_lib.load().mj_model)  # another copy of the same model: the same key
    assert key != c_ffi.model_key(env_lib.load(solver_iterations=3).mj_model)
    phys = c_physics.make(env.mj_model, env.mjx_model, env.timestep, 0.01, site=env.cup_site, body=env.cup_body,
                          num_arm_dofs=7, engine_name="ffi")
    d = jax.jit(phys.init)(env.mjx_data0)
    call = jax.ffi.ffi_call(c_ffi.TARGET, tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in d))
    with pytest.raises(Exception, match="no model registered under key 12345"):
        jax.block_until_ready(call(d.bits, jnp.zeros(7, jnp.float32), model=np.int64(12345), substeps=np.int64(5),
                                   site=np.int64(env.cup_site), nthread=np.int64(1)))


def test_the_c_engine_is_chosen_and_its_failures_named(monkeypatch, tmp_path):
    from mjx_ballcup.physics import c_ffi

    with pytest.raises(ValueError, match="unknown C backend engine 'gpu'.*auto, ffi, python"):
        c_physics.engine("gpu")
    monkeypatch.setenv(c_physics.ENGINE_ENV, "python")
    assert c_physics.engine() == "python"
    monkeypatch.setenv(c_physics.ENGINE_ENV, "nope")
    with pytest.raises(ValueError, match="'nope' \\(from MJX_BALLCUP_C_ENGINE"):
        c_physics.engine()
    # a machine without a compiler: the build names it; auto falls back to the Python host and says so
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("CXX", "no-such-compiler-xyz")
    with pytest.raises(c_ffi.BuildError, match="no C\\+\\+ compiler 'no-such-compiler-xyz'"):
        c_ffi.library_path()
    monkeypatch.setenv("CXX", "false")  # a compiler that fails: its command is named
    with pytest.raises(c_ffi.BuildError, match="building .*c_step.cc failed \\(false "):
        c_ffi.library_path()
    (tmp_path / "a_file").write_text("")  # a cache folder that cannot be made (a read-only home, say): the build
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "a_file"))  # goes to a temporary folder of the process
    monkeypatch.setattr(c_ffi, "_TEMP", {})
    with pytest.raises(c_ffi.BuildError, match="building .*c_step.cc failed \\(false .*mjx_ballcup_ffi_"):
        c_ffi.library_path()
    with pytest.warns(RuntimeWarning, match="cache folder .*a_file.* is not usable .*NotADirectoryError"):
        monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
        _xla.configure_cache()
    assert "JAX_COMPILATION_CACHE_DIR" not in os.environ  # nothing cached rather than an error on every compile

    def unavailable():
        raise c_ffi.BuildError("no compiler here")
    monkeypatch.setattr(c_ffi, "register", unavailable)
    monkeypatch.setattr(c_physics, "_ENGINE", {})
    monkeypatch.delenv(c_physics.ENGINE_ENV)
    with pytest.warns(RuntimeWarning, match="native step is not available, using the Python host.*no compiler here"):
        assert c_physics.engine() == "python"
    with pytest.raises(c_ffi.BuildError, match="no compiler here"):
        c_physics.engine("ffi")


@pytest.mark.slow
def test_the_pipeline_runs_on_mjx_and_resumes_bit_for_bit(tmp_path, capsys, cut_run):
    """``learn --task.backend mjx`` (the default on an accelerator; on the CPU the default is the C backend, which the
    README's test command runs end to end in tests/test_cli.py) at tiny sizes: two seeds as one vmapped program,
    phase (b) over two host devices, then cut back to phase (b)'s checkpoint after iteration 1 and resumed: the same
    policy bit for bit."""
    out = tmp_path / "mjx_run"
    args = ["learn", "--checkpoint-every", "1", "--task.backend", "mjx", "--seeds", "2", "--phase-a.iterations", "2",
            "--phase-b.iterations", "2", "--phase-b.samples", "2", "--phase-b.conditions", "2", "--evaluation.num", "4",
            "--evaluation.noise-scales", "1"]
    assert cli.main(args[:1] + ["--out", str(out)] + args[1:]) == 0
    assert json.loads((out / "config.json").read_text())["task"]["backend"] == "mjx"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["phase_b"]["trials"] == 8
    cut = cut_run(out, tmp_path / "cut")
    assert cli.main(args[:1] + ["--out", str(cut), "--resume"] + args[1:]) == 0
    assert "resumed from iteration 1" in capsys.readouterr().out
    a, b = np.load(out / "phase_b" / "policy.npz"), np.load(cut / "phase_b" / "policy.npz")
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(a["weights.kappa"], np.load(out / "phase_a" / "policy.npz")["weights.kappa"])


@pytest.mark.slow
def test_c_evaluations_run_on_one_device_even_when_asked_to_shard(env):
    """jax 0.10.2 deadlocks a pure_callback under shard_map on several CPU devices beyond ~100 KB per device
    (mjx_ballcup.physics.shardable); a C-backend evaluator given a two-device sharding runs unsharded: 512 starts,
    256 per device if it were split (which hangs), finish."""
    from mjx_ballcup import evaluation, physics, policyfile

    assert physics.shardable("mjx") and not physics.shardable("c")
    coupled, params, _ = policyfile.load_policy(policyfile.shipped("robust_learned"))
    cfg = rollout_lib.RolloutConfig(horizon=20)
    ev = evaluation.make_evaluator(env, coupled, cfg, sharding=rollout_lib.batch_sharding(2), backend="c")
    keys = jax.random.split(jax.random.key(9), 512)
    task = env_lib.noise(2.0)
    sig = jax.block_until_ready(ev(params, keys, task))
    assert sig.diverged.shape == (512,) and not bool(np.asarray(sig.diverged).any())


def test_the_persistent_cache_keeps_programs_that_compile_quickly(tmp_path):
    """A program that compiles in milliseconds (as the main job's start states and bookkeeping do) is written to
    the cache folder (JAX's default keeps only those of 1 s and more), and a second process reads it back."""
    import subprocess
    import sys

    code = "import mjx_ballcup, jax\nprint(float(jax.jit(lambda x: x * 3.0 + 1.0)(2.0)))\n"
    env_vars = {k: v for k, v in os.environ.items() if k != "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"}
    env_vars["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path / "jax")
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env_vars, timeout=300)
            for _ in range(2)]
    assert [r.stdout for r in runs] == ["7.0\n", "7.0\n"], runs[0].stderr[-2000:]
    assert len(list((tmp_path / "jax").glob("jit__lambda-*"))) == 1


@pytest.mark.slow  # two processes compiling a rollout program each: the long set
@pytest.mark.parametrize("engine, cached", [("ffi", True), ("python", False)])
def test_a_program_with_the_native_engine_is_kept_by_the_persistent_cache(tmp_path, engine, cached):
    """No Python callback in a native-engine program, start state included: JAX's persistent cache writes it (and a
    second process reads it back instead of compiling); the Python host's callbacks keep a program out of it."""
    import subprocess
    import sys

    code = ("import mjx_ballcup, jax\n"
            "from mjx_ballcup import env as E\n"
            "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0)\n"
            "env = E.load()\n"
            "ro = E.make_rollout(env, E.circle_policy(env), backend='c')\n"
            "d = jax.vmap(lambda k: E.reset(k, env, E.noise(1.0)))(jax.random.split(jax.random.key(0), 4))\n"
            "def rollouts(d):\n"
            "    return jax.vmap(lambda x: ro(0.05, x)[1].qpos)(d)\n"
            "print(float(jax.jit(rollouts)(d).sum()))\n")
    env_vars = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax"), MJX_BALLCUP_C_ENGINE=engine)
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env_vars, timeout=600)
            for _ in range(2)]
    assert all(r.returncode == 0 for r in runs), runs[0].stderr[-2000:]
    assert runs[0].stdout == runs[1].stdout  # the same numbers from the cached program
    entries = list((tmp_path / "jax").glob("jit_rollouts-*"))
    assert len(entries) == (1 if cached else 0), sorted(p.name for p in (tmp_path / "jax").glob("*"))
