"""Shared fixtures. Importing mjx_ballcup first sets the XLA CPU flags MJX needs; two host devices let
the sharding tests run on one CPU."""

from mjx_ballcup import _xla

_xla.set_host_device_count(2)
import mjx_ballcup  # noqa: E402,F401  (appends the MJX CPU flags before jax loads)

import jax  # noqa: E402
import pytest  # noqa: E402

from mjx_ballcup import env as env_lib  # noqa: E402


@pytest.fixture(scope="session")
def env():
    return env_lib.load()


@pytest.fixture(scope="session")
def mjx_scan(env):
    """A jitted open-loop replay of a torque sequence with mjx.step: (data0, ctrls (T, 7)) -> positions."""
    from mujoco import mjx

    m = env.mjx_model

    @jax.jit
    def run(d, ctrls):
        def f(d, u):
            d = mjx.step(m, d.replace(ctrl=u))
            return d, (d.qpos, d.qvel)

        return jax.lax.scan(f, d, ctrls)[1]

    return run
