"""Physics backends behind :class:`mjx_ballcup.types.Physics`: ``mjx`` (:mod:`mjx_ballcup.physics.mjx`, the only
module that touches MJX's private API; float32, runs on any JAX device) and ``c`` (:mod:`mjx_ballcup.physics.c`: C
MuJoCo in float64 on MuJoCo's batched thread pool, reached from the compiled program by ``jax.pure_callback``). A backend is chosen
in one place, :func:`make`."""

from __future__ import annotations

BACKENDS = ("mjx", "c")


def make(name: str, env, control_dt: float, *, reuse_kinematics: bool = True):
    """The physics backend ``name`` for a task ``env`` (:class:`mjx_ballcup.env.BallCup`) at ``control_dt``."""
    if name == "mjx":
        from mjx_ballcup.physics import mjx as mjx_physics

        return mjx_physics.make(env.mjx_model, env.timestep, control_dt, site=env.cup_site, body=env.cup_body,
                                num_arm_dofs=env.num_arm_dofs, reuse_kinematics=reuse_kinematics)
    if name == "c":
        from mjx_ballcup.physics import c as c_physics

        return c_physics.make(env.mj_model, env.mjx_model, env.timestep, control_dt, site=env.cup_site,
                              body=env.cup_body, num_arm_dofs=env.num_arm_dofs)
    raise ValueError(f"unknown physics backend {name!r}; known: {', '.join(BACKENDS)}")
