"""Shared fixtures. Two host devices let the sharding tests run on one CPU. The suite shares compiled programs
through JAX's persistent compilation cache in a folder of its own, new for each test session (so a run's time
includes its compilation) and inherited by the scripts the tests start as subprocesses."""

import os
import tempfile

if "MJX_BALLCUP_TEST_CACHE" not in os.environ:  # one folder per session, shared by xdist workers and subprocesses
    os.environ["MJX_BALLCUP_TEST_CACHE"] = tempfile.mkdtemp(prefix="mjx_ballcup_test_cache_")
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ["MJX_BALLCUP_TEST_CACHE"]

from mjx_ballcup import _xla  # noqa: E402

_xla.set_host_device_count(2)
import jax  # noqa: E402
import pytest  # noqa: E402

import mjx_ballcup  # noqa: E402,F401  (appends the MJX CPU flags before jax loads)
from mjx_ballcup import env as env_lib  # noqa: E402


@pytest.fixture(scope="session")
def env():
    return env_lib.load()


@pytest.fixture(scope="session")
def cut_run():
    """``cut_run(finished, dst)``: a copy of a finished run folder cut back to its phase-(b) checkpoint after
    iteration 1, as if killed there (phase (a) finished), for a ``--resume`` to continue; the folders of the other
    processes of a multi-process run (``process_k``) are cut back with it."""
    import json
    import shutil

    def cut_in_place(folder):
        if folder.name.startswith("process_"):  # another process of the run: its checkpoints are process 0's
            assert not (folder / "phase_b" / "checkpoints").exists()
        else:
            shutil.rmtree(folder / "phase_b" / "checkpoints" / "2")
        os.remove(folder / "phase_b" / "policy.npz")
        status = json.loads((folder / "status.json").read_text())
        (folder / "status.json").write_text(json.dumps(status | dict(state="running", finished_phases=["a"])))

    def cut(finished, dst):
        shutil.copytree(finished, dst)
        for folder in [dst, *sorted(dst.glob("process_*"))]:
            cut_in_place(folder)
        return dst

    return cut


@pytest.fixture(scope="session")
def mjx_scan(env):
    """A jitted open-loop replay of a torque sequence with mjx.step: (data0, ctrls (T, 7)) -> positions."""
    from mjx_ballcup.physics.mjx import mjx

    m = env.mjx_model

    @jax.jit
    def run(d, ctrls):
        def f(d, u):
            d = mjx.step(m, d.replace(ctrl=u))
            return d, (d.qpos, d.qvel)

        return jax.lax.scan(f, d, ctrls)[1]

    return run
