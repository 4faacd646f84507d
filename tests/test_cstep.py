"""The public C step for any MuJoCo model (mjx_ballcup.physics.cstep) against mj_step, step for step, bit for bit."""

import glob
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_ballcup.physics import cstep

PENDULUM = """
<mujoco>
  <option timestep="0.005"/>
  <worldbody>
    <body pos="0 0 1">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.05"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.03" mass="1"/>
    </body>
  </worldbody>
  <actuator><motor joint="hinge" gear="1" ctrlrange="-2 2"/></actuator>
</mujoco>
"""

# a free box and ball dropped on a floor beside an arm that swings into them; a filtered actuator carries act
CONTACTS = """
<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <geom type="plane" size="2 2 0.1"/>
    <body pos="0 0 0.3">
      <joint name="shoulder" type="hinge" axis="0 0 1" damping="0.2"/>
      <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.04"/>
      <body pos="0.4 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" damping="0.1"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.04"/>
      </body>
    </body>
    <body pos="0.5 0.3 0.25"><freejoint/><geom type="box" size="0.05 0.05 0.05" mass="0.2"/></body>
    <body pos="0.3 -0.3 0.4"><freejoint/><geom type="sphere" size="0.06" mass="0.3"/></body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" gear="2" ctrlrange="-1 1"/>
    <general joint="elbow" dyntype="filter" dynprm="0.05" gainprm="3" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""


def _humanoid():
    import mujoco.mjx

    found = sorted(glob.glob(os.path.join(os.path.dirname(mujoco.mjx.__file__), "test_data", "humanoid",
                                          "humanoid.xml")))
    if not found:
        pytest.skip("mujoco-mjx ships no test_data/humanoid/humanoid.xml here")
    return mujoco.MjModel.from_xml_path(found[0])


MODELS = {"pendulum": lambda: mujoco.MjModel.from_xml_string(PENDULUM),
          "contacts": lambda: mujoco.MjModel.from_xml_string(CONTACTS), "humanoid": _humanoid}


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def _controls(m, steps, seed):
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    lo, hi = np.where(m.actuator_ctrllimited, lo, -1.0), np.where(m.actuator_ctrllimited, hi, 1.0)
    return np.random.default_rng(seed).uniform(lo, hi, (steps, m.nu))


def _start(m, seed):
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    d.qvel[:] = rng.normal(0.0, 0.3, m.nv)
    return d


def _reference(m, d, controls, nstep=1):
    """mj_step on one MjData, the rows after each call."""
    rows = []
    for u in controls:
        d.ctrl[:] = u
        for _ in range(nstep):
            mujoco.mj_step(m, d)
        rows.append(cstep.get_state(m, d))
    return np.stack(rows)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_a_scan_of_steps_is_mj_step_bit_for_bit(name):
    m = MODELS[name]()
    steps = 200 if name != "humanoid" else 100
    d = _start(m, 0)
    row0, controls = cstep.get_state(m, d), _controls(m, steps, 1)
    step = cstep.make_step(m)

    @jax.jit
    def run(row, us):
        return jax.lax.scan(lambda r, u: (step(r, u),) * 2, row, us)[1]

    got = np.asarray(run(row0, controls))
    want = _reference(m, d, controls)
    assert got.dtype == np.float64 and got.shape == (steps, cstep.state_size(m))
    np.testing.assert_array_equal(got, want)
    if name != "pendulum":
        assert d.ncon > 0  # the model's contacts took part


def test_a_batch_under_vmap_is_each_row_on_its_own_for_any_thread_count():
    m = MODELS["contacts"]()
    starts = [_start(m, s) for s in range(5)]
    rows = np.stack([cstep.get_state(m, d) for d in starts])
    controls = np.stack([_controls(m, 40, 10 + s) for s in range(5)])  # (B, T, nu)
    want = np.stack([_reference(m, d, u)[-1] for d, u in zip(starts, controls, strict=True)])
    for threads in (1, 2, 3):
        step = cstep.make_step(m, threads=threads)

        def run(row, us, step=step):
            return jax.lax.fori_loop(0, us.shape[0], lambda t, r: step(r, us[t]), row)

        np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(run))(rows, controls)), want)
    batched = cstep.make_step(m)  # a batch shape without vmap, the controls broadcast against it
    one = np.asarray(jax.jit(batched)(rows[:, None, :], controls[:, 0][None]))  # (5, 1, n) x (1, 5, nu)
    assert one.shape == (5, 5, rows.shape[1])
    ref = _reference(m, _start(m, 2), controls[3, :1])[-1]
    np.testing.assert_array_equal(one[2, 3], ref)


def test_nstep_calls_mj_step_that_many_times_and_none_keeps_the_rows_controls():
    m = MODELS["contacts"]()
    d = _start(m, 3)
    controls = _controls(m, 6, 4)
    row, step = cstep.get_state(m, d), cstep.make_step(m, nstep=4)
    got = np.asarray(jax.jit(lambda r, us: jax.lax.scan(lambda r, u: (step(r, u),) * 2, r, us)[1])(row, controls))
    np.testing.assert_array_equal(got, _reference(m, d, controls, nstep=4))
    held = got[-1]
    assert np.array_equal(held[cstep.ctrl_slice(m)], controls[-1])
    np.testing.assert_array_equal(np.asarray(cstep.make_step(m, nstep=3)(held)),
                                  np.asarray(cstep.make_step(m, nstep=3)(held, controls[-1])))


def test_the_step_keeps_the_model_it_was_made_with():
    m = MODELS["pendulum"]()
    d = _start(m, 5)
    row, u = cstep.get_state(m, d), np.array([0.7])
    step = cstep.make_step(m)
    m.opt.timestep = 0.02  # after make_step: not seen by that step
    got = np.asarray(step(row, u))
    fresh = MODELS["pendulum"]()
    np.testing.assert_array_equal(got, _reference(fresh, _start(fresh, 5), [u])[-1])
    assert not np.array_equal(np.asarray(cstep.make_step(m)(row, u)), got)


def test_an_unstable_row_comes_back_nan_instead_of_reset():
    m = MODELS["pendulum"]()
    row = cstep.get_state(m, mujoco.MjData(m))
    bad = row.copy()
    bad[1] = np.nan  # qpos
    out = np.asarray(jax.jit(cstep.make_step(m))(np.stack([row, bad]), np.zeros((2, 1))))
    assert np.all(np.isfinite(out[0])) and np.all(np.isnan(out[1]))


def test_get_and_set_state_round_trip():
    m = MODELS["contacts"]()
    d = _start(m, 6)
    for _ in range(50):
        mujoco.mj_step(m, d)
    row = cstep.get_state(m, d)
    other = mujoco.MjData(m)
    cstep.set_state(m, other, row)
    np.testing.assert_array_equal(cstep.get_state(m, other), row)
    with pytest.raises(ValueError, match=f"a row of {row.size} numbers"):
        cstep.set_state(m, other, row[:-1])


def test_bad_input_is_named():
    m = MODELS["pendulum"]()
    row = cstep.get_state(m, mujoco.MjData(m))
    step = cstep.make_step(m)
    with jax.enable_x64(False):
        with pytest.raises(TypeError, match="float64.*jax_enable_x64"):
            step(jnp.asarray(row), np.zeros(1))
    with pytest.raises(ValueError, match=f"end in {row.size} numbers"):
        step(row[:-1], np.zeros(1))
    with pytest.raises(ValueError, match="end in 1 numbers"):
        step(row, np.zeros(2))
    with pytest.raises(ValueError, match="does not broadcast"):
        step(np.stack([row] * 3), np.zeros((2, 1)))
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="nstep must be a whole number"):
            cstep.make_step(m, nstep=bad)
    with pytest.raises(ValueError, match="threads must be"):
        cstep.make_step(m, threads=0)
    with pytest.raises(TypeError, match="MjModel is needed"):
        cstep.make_step(mujoco.MjData(m))


def test_the_readme_block_runs_as_written(tmp_path):
    """The README's "C MuJoCo inside jit" block, in a fresh process (it turns on jax_enable_x64 for good), on a model
    file named as there; its rows are then mj_step's."""
    import re
    import subprocess
    import sys

    readme = open(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md")).read()
    section = readme[readme.index("## C MuJoCo inside jit"):]
    (code,) = re.findall(r"```python\n(.*?)```", section, re.S)[:1]
    (tmp_path / "model.xml").write_text(CONTACTS)
    check = ("\nimport numpy as np\nd = mujoco.MjData(m)\nmujoco.mj_step(m, d)\n"
             "assert rows.shape == (8, cstep.state_size(m)) and rows.dtype == np.float64\n"
             "assert all(np.array_equal(np.asarray(r), cstep.get_state(m, d)) for r in rows)\nprint('ok')\n")
    res = subprocess.run([sys.executable, "-c", code + check], cwd=tmp_path, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0 and res.stdout.strip().endswith("ok"), res.stderr[-3000:]
