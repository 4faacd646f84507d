"""Physics backends behind :class:`mjx_ballcup.types.Physics`. MJX is the one backend today
(:mod:`mjx_ballcup.physics.mjx`, the only module that touches MJX's private API); a backend is chosen in one
place, :func:`make`."""

from __future__ import annotations

BACKENDS = ("mjx",)


def make(name: str, env, control_dt: float, *, reuse_kinematics: bool = True):
    """The physics backend ``name`` for a task ``env`` (:class:`mjx_ballcup.env.BallCup`) at ``control_dt``."""
    if name == "mjx":
        from mjx_ballcup.physics import mjx as mjx_physics

        return mjx_physics.make(env.mjx_model, env.timestep, control_dt, site=env.cup_site, body=env.cup_body,
                                num_arm_dofs=env.num_arm_dofs, reuse_kinematics=reuse_kinematics)
    raise ValueError(f"unknown physics backend {name!r}; known: {', '.join(BACKENDS)}")
