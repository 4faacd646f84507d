"""mjx_ballcup: perceptually coupled motor primitives learned with PoWER on Ball-in-a-Cup in MuJoCo MJX.

Kober, Mohler & Peters (2008), "Learning perceptual coupling for motor primitives".

    import mjx_ballcup as mb
    mb.setup_host_devices()             # one XLA CPU device per core (before anything runs on jax)
    cfg = mb.default_config()           # or mb.preset("paper"), mb.load_config("runs/x/config.json")
    result = mb.run(cfg, out="runs/x")  # imitation -> phase (a) -> ybar -> phase (b) -> held-out evaluation
    rows = mb.evaluate(result.policy, noise_scales=(1, 2, 3), num=500)

Importing the package appends the XLA CPU flags MJX needs and turns on JAX's persistent compilation cache
(:mod:`mjx_ballcup._xla`) before jax initialises; the rest loads lazily, on first use.
"""

from mjx_ballcup import _xla

_xla.configure()

__version__ = "0.2.0"

_LAZY = {
    "Config": ("mjx_ballcup.config", "Config"),
    "default_config": ("mjx_ballcup.config", "default_config"),
    "preset": ("mjx_ballcup.config", "preset"),
    "PRESETS": ("mjx_ballcup.config", "PRESETS"),
    "load_config": ("mjx_ballcup.config", "load"),
    "save_config": ("mjx_ballcup.config", "save"),
    "override": ("mjx_ballcup.config", "override"),
    "run": ("mjx_ballcup.pipeline", "run"),
    "evaluate": ("mjx_ballcup.evaluation", "evaluate"),
    "load_policy": ("mjx_ballcup.policyfile", "load_policy"),
    "save_policy": ("mjx_ballcup.policyfile", "save_policy"),
    "sweep": ("mjx_ballcup.study", "sweep"),
    "tune_and_test": ("mjx_ballcup.selection", "tune_and_test"),
    "Candidate": ("mjx_ballcup.selection", "Candidate"),
    "Starts": ("mjx_ballcup.selection", "Starts"),
    "objective": ("mjx_ballcup.blackbox", "objective"),
    "make_env": ("mjx_ballcup.stepenv", "make_env"),
    "stats": ("mjx_ballcup.stats", None),
    "strategies": ("mjx_ballcup.strategies", None),
}


def setup_host_devices(n: int | None = None) -> int:
    """Ask XLA for ``n`` CPU devices (default: one per core, at most 8) so batches and seeds shard over the cores.

    Must run before jax initialises its backend (before the first computation); returns ``n``.
    """
    import os

    given = n is not None
    if not given and "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        given = False  # the user's own XLA_FLAGS setting stays
        flag = [f for f in os.environ["XLA_FLAGS"].split() if "xla_force_host_platform_device_count" in f][-1]
        n = int(flag.split("=", 1)[1])
    n = max(1, min(8, os.cpu_count() or 1)) if n is None else int(n)
    if n < 1:
        raise ValueError(f"need at least 1 host device, got {n}")
    if _xla.backend_initialised():
        import jax

        have = len(jax.devices())
        if have != n:
            msg = (f"jax is already initialised with {have} device(s), not {n}; call setup_host_devices() before "
                   "the first jax computation (or import of mujoco.mjx)")
            if given:
                raise RuntimeError(msg)
            import warnings

            warnings.warn(msg, RuntimeWarning, stacklevel=2)
        return have
    _xla.set_host_device_count(n)
    return n


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        mod = importlib.import_module(module)
        value = mod if attr is None else getattr(mod, attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'mjx_ballcup' has no attribute {name!r}")


__all__ = ["setup_host_devices", "__version__", *_LAZY]
