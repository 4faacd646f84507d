"""The shipped teacher demonstration and the kinematic cup it was made with."""

import json

import numpy as np
import pytest

from mjx_ballcup import demonstration as demo_lib
from mjx_ballcup.imitation import DemonstrationError


def test_shipped_demonstration_is_human_like_and_documented():
    demo = demo_lib.load()
    dt = np.diff(demo.time)
    assert abs(1 / dt.mean() - 120) < 1e-6 and 1.5 <= demo.time[-1] <= 2.0
    speed = np.linalg.norm(np.diff(demo.cup, axis=0) / dt[:, None], axis=1)
    assert 0.5 < speed.max() < 3.0  # m/s, a human swing (peak ~1.5 m/s), noise included
    for key in ("spline_params", "marker_noise_m", "ball_in_cup", "peak_speed_m_s", "peak_acc_m_s2", "search"):
        assert key in demo.meta
    assert demo.meta["peak_acc_m_s2"] < 30


def test_replaying_the_demonstration_spline_reproduces_the_recording(env):
    demo = demo_lib.load()
    again = demo_lib.record(env, np.array(demo.meta["spline_params"]), seed=0)
    np.testing.assert_allclose(again.cup, demo.cup, atol=1e-9)
    np.testing.assert_allclose(again.ball, demo.ball, atol=1e-9)
    assert again.meta["ball_in_cup"] == demo.meta["ball_in_cup"]


def test_kinematic_cup_has_the_arm_models_cup(env):
    kin = demo_lib.KinematicCup(env)
    a, b = env.mj_model, kin.model
    names = [a.geom(g).name for g in range(a.ngeom) if a.geom(g).name.startswith("cup_")]
    assert len(names) == 9
    for n in names:
        np.testing.assert_array_equal(a.geom(n).size, b.geom(n).size)
        np.testing.assert_array_equal(a.geom(n).pos, b.geom(n).pos)
    np.testing.assert_array_equal(a.tendon_range, b.tendon_range)
    assert a.opt.timestep == b.opt.timestep


def test_clamped_spline_passes_its_knots_at_rest_at_the_ends():
    kt = np.array([0.0, 0.5, 1.0, 1.5])
    kx = np.array([[0.0], [1.0], [-0.5], [0.2]])
    x, xd, _ = demo_lib.clamped_spline(kt, kx, kt)
    np.testing.assert_allclose(x, kx, atol=1e-12)
    assert abs(xd[0, 0]) < 1e-12 and abs(xd[-1, 0]) < 1e-12


def test_bad_demonstration_files(tmp_path):
    with pytest.raises(DemonstrationError, match="no demonstration file"):
        demo_lib.load(str(tmp_path / "missing.npz"))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    with pytest.raises(DemonstrationError, match="not a readable"):
        demo_lib.load(str(bad))
    t = np.linspace(0, 1, 50)
    np.savez(tmp_path / "nan.npz", time=t, cup=np.c_[t, t, t * np.nan], ball=np.zeros((50, 3)), meta=json.dumps({}))
    with pytest.raises(DemonstrationError, match="NaN"):
        demo_lib.load(str(tmp_path / "nan.npz"))
    np.savez(tmp_path / "nometa.npz", time=t, cup=np.zeros((50, 3)), ball=np.zeros((50, 3)))
    with pytest.raises(DemonstrationError, match="not a readable"):
        demo_lib.load(str(tmp_path / "nometa.npz"))


def test_rim_miss_against_hand_made_paths(env):
    """The ball's distance from the cup where it first comes down through the rim plane, on paths made by hand."""
    depth = env.geometry.cup_depth
    t = np.linspace(0.0, 1.0, 101)
    cup = np.zeros((101, 3))
    ball = np.stack([np.full(101, 0.03), np.full(101, -0.04), depth + 0.2 - 0.4 * t], -1)  # straight down
    assert demo_lib.rim_miss(env, cup, ball) == pytest.approx(0.05, abs=1e-12)
    assert np.isnan(demo_lib.rim_miss(env, cup, ball[::-1]))  # coming up through the plane does not count
    assert np.isnan(demo_lib.rim_miss(env, cup, ball + [0, 0, 1.0]))  # never reaches the rim
    # the first downward crossing decides: down at 5 cm, up, then down again at the cup's centre
    z = depth + 0.1 * np.cos(4 * np.pi * t)
    x = np.where(t < 0.5, 0.05, 0.0)
    path = np.stack([x, np.zeros(101), z], -1)
    assert demo_lib.rim_miss(env, cup, path) == pytest.approx(0.05)
    # batched, and a cup rotated upside down: the rim plane is the cup's, the distance the world's x-y
    both = demo_lib.rim_miss(env, np.stack([cup, cup]), np.stack([ball, ball[::-1]]))
    assert both[0] == pytest.approx(0.05) and np.isnan(both[1])
    flip = np.broadcast_to(np.diag([1.0, -1.0, -1.0]), (101, 3, 3))
    upside = np.stack([np.full(101, 0.03), np.full(101, -0.04), -(depth + 0.2 - 0.4 * t)], -1)  # down, cup frame
    assert demo_lib.rim_miss(env, cup, upside, flip) == pytest.approx(0.05)


def test_the_second_demonstration_misses_clearly():
    """data/demonstration_far.npz: the teacher's ball comes down 15-25 cm from the cup (a clear miss, for phase (a)
    from far, experiments/paper_protocol.py), made by the shipped search with its command recorded."""
    from importlib import resources

    from mjx_ballcup import env as env_lib

    path = str(resources.files("mjx_ballcup") / "data" / "demonstration_far.npz")
    demo = demo_lib.load(path)
    miss = demo_lib.rim_miss(env_lib.load(), demo.cup, demo.ball)
    assert 0.15 <= miss <= 0.25 and not demo.meta["ball_in_cup"]
    assert demo.meta["search"]["miss_range"] == [0.18, 0.25]
    note = (resources.files("mjx_ballcup") / "data" / "demonstration_far.md").read_text()
    assert "make_demonstration.py --miss-range 0.18 0.25" in note
