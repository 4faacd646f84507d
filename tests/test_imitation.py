"""Imitation by locally weighted regression: accuracy, kernels, noise, bootstrapping, bad input."""

import jax
import numpy as np
import pytest

from mjx_ballcup import coupling, dmp, imitation

DURATION = 1.5


def demo(t):
    """A smooth 3-D movement from rest to rest over 1.5 s."""
    s = np.clip(t / DURATION, 0, 1)
    b = s**3 * (10 - 15 * s + 6 * s * s)
    return np.stack([0.2 * np.sin(np.pi * b) ** 2 - 0.1 * b, 0.1 * np.sin(2 * np.pi * b),
                     0.15 * b + 0.05 * np.sin(np.pi * b) ** 2], -1)


def rms_error(cfg, params, steps=151, dt=0.01):
    x = np.asarray(jax.jit(lambda p: dmp.integrate(cfg, p, dt, steps)[0])(params))
    return float(np.sqrt(np.mean(np.sum((x - demo(np.arange(steps) * dt)) ** 2, axis=-1))))


def test_91_kernels_reproduce_the_demonstration_below_1mm_and_error_falls_with_n():
    t = np.arange(0, DURATION + 1e-9, 1 / 120)
    errors = {}
    for n in (11, 31, 61, 91, 151):
        cfg = dmp.DMPConfig(num_kernels=n)
        errors[n] = rms_error(cfg, imitation.fit(cfg, (t, demo(t))))
    print("\nRMS position error of the imitated 1.5 s movement (120 Hz samples, 100 Hz primitive):")
    for n, e in errors.items():
        print(f"  N = {n:3d}: {1e3 * e:7.3f} mm")
    assert errors[91] < 1e-3
    values = list(errors.values())
    assert all(a > b for a, b in zip(values, values[1:]))


def test_noisy_motion_capture_still_reproduces_the_clean_path():
    """1 mm (std) marker noise at 120 Hz; the smoothing differentiator keeps the clean path within 3 mm."""
    t = np.arange(0, DURATION + 1e-9, 1 / 120)
    noisy = demo(t) + np.random.default_rng(0).normal(0, 1e-3, (len(t), 3))
    cfg = dmp.DMPConfig(num_kernels=91)
    err = rms_error(cfg, imitation.fit(cfg, (t, noisy), bandwidth=0.04))
    print(f"noisy 120 Hz demonstration: RMS error to the clean path {1e3 * err:.2f} mm")
    assert err < 3e-3


def test_several_demonstrations_and_any_sampling_rate():
    cfg = dmp.DMPConfig(num_kernels=91)
    t1 = np.arange(0, DURATION + 1e-9, 1 / 120)
    t2 = np.sort(np.r_[0.0, np.random.default_rng(1).uniform(0, DURATION, 400), DURATION])  # irregular
    t2 = np.unique(t2)
    p = imitation.fit(cfg, [(t1, demo(t1)), (t2, demo(t2))])
    assert rms_error(cfg, p) < 2e-3


def test_bootstrapped_coupled_fit():
    cfg = coupling.CoupledConfig(dmp=dmp.DMPConfig(num_kernels=91), num_coupling_kernels=11)
    t = np.arange(0, DURATION + 1e-9, 1 / 120)
    def rel(t):  # the ball relative to the cup, from rest to rest
        b = (t / DURATION) ** 3 * (10 - 15 * t / DURATION + 6 * (t / DURATION) ** 2)
        return np.stack([0.1 * np.sin(np.pi * b) ** 2, 0 * t, -0.4 + 0.43 * b], -1)

    cup = demo(t) + np.array([0.4, 0.0, 1.1])
    weights, prim = imitation.fit_coupled(cfg, t, cup, cup + rel(t))
    # the fitted forcing weights live in the learnable vector (non-zero), not twice in the fixed primitive
    assert np.abs(np.asarray(weights.w)).max() > 1 and np.all(np.asarray(prim.cup.w) == 0)
    ybar = np.asarray(dmp.integrate(cfg.dmp, prim.ybar, 0.01, 151)[0])
    np.testing.assert_allclose(ybar, rel(np.arange(151) * 0.01), atol=1e-3)
    x = np.asarray(dmp.integrate(cfg.dmp, prim.cup._replace(w=weights.w), 0.01, 151)[0])
    assert np.sqrt(np.mean(np.sum((x - np.array([0.4, 0.0, 1.1]) - demo(np.arange(151) * 0.01)) ** 2, -1))) < 1e-3
    with pytest.raises(imitation.DemonstrationError, match="differ in shape"):
        imitation.fit_coupled(cfg, t, cup, (cup + rel(t))[:, :2])


@pytest.mark.parametrize("case, match", [
    ("short", "too short"),
    ("nan", "NaN or inf"),
    ("inf", "NaN or inf"),
    ("lengths", "time stamps but"),
    ("dims", "dimensions"),
    ("order", "strictly increasing"),
    ("repeat", "strictly increasing"),
    ("duration", "too short"),
])
def test_bad_demonstrations_raise_clear_errors(case, match):
    cfg = dmp.DMPConfig(num_kernels=11)
    t = np.arange(0, DURATION + 1e-9, 1 / 120)
    x = demo(t)
    if case == "short":
        t, x = t[:5], x[:5]
    elif case == "nan":
        x[20, 1] = np.nan
    elif case == "inf":
        x[3, 0] = np.inf
    elif case == "lengths":
        x = x[:-3]
    elif case == "dims":
        x = x[:, :2]
    elif case == "order":
        t = t.copy()
        t[10], t[11] = t[11], t[10]
    elif case == "repeat":
        t = t.copy()
        t[30] = t[29]
    elif case == "duration":
        t = np.linspace(0, 0.02, 20)
        x = demo(t)
    with pytest.raises(imitation.DemonstrationError, match=match):
        imitation.fit(cfg, (t, x))
