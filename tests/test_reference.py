"""The full closed loop (coupled DMP + OSC + physics) over 2 s, coupling and contacts active, against an independent
reference: the same equations in NumPy float64 on C MuJoCo (mjx_ballcup.reference), cup and ball compared; with MJX
physics and with the C backend (mjx_ballcup.physics.c), and the two backends against each other."""


import jax
import numpy as np
import pytest

from mjx_ballcup import build, osc, policyfile, reference
from mjx_ballcup import env as env_lib
from mjx_ballcup import rollout as rollout_lib

# with the CLI tests on one worker (the reference test reuses their programs); in the long set (-m slow), so that
# the README's test command stays within 5 minutes
pytestmark = [pytest.mark.xdist_group("pipeline"), pytest.mark.slow]


POLICY = policyfile.shipped("reproduce_b_best")  # a learned coupling (kappa, delta != 0) that catches most starts


@pytest.fixture(scope="module")
def runs(env):
    coupled, params, _ = policyfile.load_policy(POLICY)
    keys = jax.random.split(jax.random.key(1_000_003), 4)
    starts = [env_lib.reset(k, env, env_lib.noise(1.0)) for k in keys]
    mjx_runs = [build.nominal_rollout(env, coupled, params, rollout_lib.RolloutConfig(), data0=d, backend="mjx")
                for d in starts]
    ref = reference.CoupledPrimitiveNP(coupled, params)
    sub = round(coupled.control_dt / env.timestep)
    ref_runs = [reference.coupled_rollout(env, ref, np.asarray(d.qpos, np.float64), np.asarray(d.qvel, np.float64),
                                          200, sub, osc.OSCGains()) for d in starts]
    c_runs = [build.nominal_rollout(env, coupled, params, rollout_lib.RolloutConfig(), data0=d, backend="c")
              for d in starts]
    return coupled, params, mjx_runs, ref_runs, c_runs


def test_closed_loop_matches_the_numpy_c_reference_over_2_s(env, runs):
    coupled, params, mjx_runs, ref_runs, _ = runs
    caught = 0
    for (traj, sig), (cup_r, ball_r) in zip(mjx_runs, ref_runs):
        cup_err = np.abs(np.asarray(traj.cup_pos) - cup_r).max()
        ball_err = np.abs(np.asarray(traj.ball_pos) - ball_r).max()
        y = ball_r - cup_r
        local = env_lib.ball_in_cup_frame(cup_r[-1], env.cup_home_rot, ball_r[-1])
        inside = 0 < local[2] < env.geometry.cup_depth and np.linalg.norm(local[:2]) < env.geometry.cup_inner_radius
        caught += bool(inside)
        print(f"2 s closed loop, MJX vs NumPy/C: max cup diff {1e3 * cup_err:.3f} mm, ball {1e3 * ball_err:.3f} mm; "
              f"ball in cup (reference) {inside}, MJX {bool(sig.success)}; the ball moves up to "
              f"{1e3 * np.abs(y - y[0]).max():.0f} mm relative to the cup")
        assert bool(sig.success) == bool(inside)
        assert cup_err < 1e-3 and ball_err < 3e-3
    assert caught >= 1  # the ball lands in the cup: the contacts act over the last part of such a rollout
    assert np.abs(np.asarray(params.weights.kappa)).max() > 0  # and the coupling acts throughout


def test_the_c_backend_matches_the_reference_and_mjx_over_2_s(env, runs):
    """The same float64 C physics as the reference: only the control law's float32 (JAX) against float64 (NumPy)
    differs, so the paths agree to 1e-4 m; against MJX's float32 physics within the bars above, success identical."""
    _, _, mjx_runs, ref_runs, c_runs = runs
    for (tc, sc), (tm, sm), (cup_r, ball_r) in zip(c_runs, mjx_runs, ref_runs, strict=True):
        err_ref = max(np.abs(np.asarray(tc.cup_pos) - cup_r).max(), np.abs(np.asarray(tc.ball_pos) - ball_r).max())
        cup_m = np.abs(np.asarray(tc.cup_pos) - np.asarray(tm.cup_pos)).max()
        ball_m = np.abs(np.asarray(tc.ball_pos) - np.asarray(tm.ball_pos)).max()
        print(f"2 s closed loop, C backend vs NumPy/C reference {1e3 * err_ref:.4f} mm; vs MJX: cup {1e3 * cup_m:.3f} "
              f"mm, ball {1e3 * ball_m:.3f} mm; success C {bool(sc.success)}, MJX {bool(sm.success)}")
        assert err_ref < 1e-4
        assert cup_m < 1e-3 and ball_m < 3e-3
        assert bool(sc.success) == bool(sm.success)
    assert sum(bool(sc.success) for _, sc in c_runs) >= 1
