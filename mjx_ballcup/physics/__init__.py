"""Physics backends behind :class:`mjx_ballcup.types.Physics`: ``mjx`` (:mod:`mjx_ballcup.physics.mjx`, the only
module that touches MJX's private API; float32, runs on any JAX device) and ``c`` (:mod:`mjx_ballcup.physics.c`: C
MuJoCo in float64, reached from the compiled program by a native XLA FFI handler or ``jax.pure_callback``).
A backend is chosen in one place, :func:`make`; ``"auto"`` (:data:`DEFAULT`) is C MuJoCo when JAX runs on the CPU and
MJX on an accelerator (:func:`resolve`)."""

from __future__ import annotations

BACKENDS = ("mjx", "c")
CHOICES = ("auto",) + BACKENDS  # what a configuration or a flag may name
DEFAULT = "auto"
SHIPPED = "mjx"  # the physics every result under results/ was computed with: the experiments' scripts keep it


def resolve(name: str) -> str:
    """The backend ``name`` stands for: ``"auto"`` is ``"c"`` where JAX's default backend is the CPU (C MuJoCo on all
    cores steps this model about 4x faster per core than MJX, ``docs/benchmarks.md``), ``"mjx"`` on a GPU or TPU."""
    if name == "auto":
        import jax

        return "c" if jax.default_backend() == "cpu" else "mjx"
    if name not in BACKENDS:
        raise ValueError(f"unknown physics backend {name!r}; known: {', '.join(CHOICES)}")
    return name


def shardable(name: str) -> bool:
    """Whether the backend's rollouts may be split over several JAX devices (``shard_map``).

    MJX: always. The C backend: only over several processes with one JAX device each and the native engine
    (:func:`mjx_ballcup.physics.c.engine`), each process stepping its own shard on its own native threads. Not within
    one process: its physics already runs on all cores from one device (117k env-steps/s on one JAX device against
    122k split over two, batch 256; the native engine serves one call at a time per model), and on jax 0.10.2 a
    ``jax.pure_callback`` (the Python engine) inside a ``lax.scan`` inside ``shard_map`` over two CPU devices
    deadlocks (every thread idle) once a callback moves more than about 100 KB per device
    (``benchmarks/callback_shard_map_hang.py``, without this package: 64 x 300 float32 per device finishes, 128 x 300
    hangs, one device finishes 1024 x 300).
    """
    if resolve(name) != "c":
        return True
    import jax

    if jax.process_count() == 1 or jax.local_device_count() != 1:
        return False
    from mjx_ballcup.physics import c as c_physics

    return c_physics.engine() == "ffi"


def make(name: str, env, control_dt: float, *, reuse_kinematics: bool = True, c_engine: str | None = None):
    """The physics backend ``name`` for a task ``env`` (:class:`mjx_ballcup.env.BallCup`) at ``control_dt``
    (``c_engine``: the C backend's engine, :func:`mjx_ballcup.physics.c.engine`). Its ``with_model(draw)`` steps one
    rollout's drawn model (:mod:`mjx_ballcup.uncertainty`) under the controller's nominal law, with the draw's
    torque noise."""
    from mjx_ballcup import uncertainty

    name = resolve(name)
    if name == "mjx":
        from mjx_ballcup.physics import mjx as mjx_physics

        cup = (env.cup_body, uncertainty.nominal(env).cup_walls)
        drawn = lambda m, draw: uncertainty.mjx_model(m, draw, tendon=env.string_tendon,  # noqa: E731
                                                      ball_body=env.ball_body, cup=cup)
        phys = mjx_physics.make(env.mjx_model, env.timestep, control_dt, site=env.cup_site, body=env.cup_body,
                                num_arm_dofs=env.num_arm_dofs, reuse_kinematics=reuse_kinematics, drawn_model=drawn)
    elif name == "c":
        from mjx_ballcup.physics import c as c_physics

        phys = c_physics.make(env.mj_model, env.mjx_model, env.timestep, control_dt, site=env.cup_site,
                              body=env.cup_body, num_arm_dofs=env.num_arm_dofs, engine_name=c_engine,
                              model_fields=(env.string_tendon, env.ball_body))
    else:
        raise AssertionError(name)
    nom = uncertainty.nominal(env)
    backend_with_model = phys.with_model
    if backend_with_model is None:
        return phys
    return phys._replace(with_model=lambda draw: uncertainty.perturbed(backend_with_model(draw), draw, nom,
                                                                       phys.substeps * phys.timestep))
