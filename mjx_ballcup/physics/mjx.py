"""MJX as the physics backend: the split step and the arm's kinematics and dynamics from MJX's forward pass.

Each control step
  1. runs the position and velocity stages of MuJoCo's forward pass on the current state (kinematics,
     inertia, collisions, constraints, bias forces): the same computation ``mjx.step`` starts with
     (:func:`position_velocity_stage`);
  2. reads the end effector's pose, velocity, Jacobian, Jdot qdot (MJX's exact ``jac_dot``), the arm's mass
     matrix and bias forces from it (:func:`arm_kinematics`);
  3. finishes that physics step with the torques (actuation, acceleration, constraint solver, integrator)
     without recomputing kinematics (:func:`finish_step`), then runs the remaining ``substeps - 1`` plain
     ``mjx.step`` calls holding the torques (zero-order hold).

This is the only module of the package that imports MJX's private modules (``mujoco.mjx._src``). Importing
mujoco.mjx prints "Failed to import warp" lines when the optional warp package is absent (it is not needed
on the CPU): :func:`import_mjx` swallows exactly those lines and lets anything else through.
"""

from __future__ import annotations

import contextlib
import io
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np

from mjx_ballcup.types import ArmKinematics, Physics

_WARP_LINE = re.compile(r"^Failed to import (mujoco_)?warp: .*No module named '?warp'?.*$")


def import_mjx():
    """``mujoco.mjx``, imported without its "Failed to import warp" lines on stdout (other output is kept)."""
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx
    kept = [line for line in buf.getvalue().splitlines() if line and not _WARP_LINE.match(line)]
    if kept:
        print("\n".join(kept))
    return mjx


mjx = import_mjx()
from mujoco.mjx._src import support as _mjx_support  # noqa: E402
from mujoco.mjx._src.types import IntegratorType  # noqa: E402


def put_model(mj_model):
    # this process's first device: MJX's own default, jax.devices()[0], is process 0's device in a multi-process run
    return mjx.put_model(mj_model, device=jax.local_devices()[0])


def put_data(mj_model, mj_data):
    return mjx.put_data(mj_model, mj_data, device=jax.local_devices()[0])


def position_velocity_stage(m, d):
    """The first half of ``mjx.step``: kinematics, inertia, collisions, constraints, bias forces."""
    return mjx.fwd_velocity(m, mjx.fwd_position(m, d))


def finish_step(m, d):
    """The second half of ``mjx.step`` on a data that has been through :func:`position_velocity_stage`."""
    d = mjx.fwd_actuation(m, d)
    d = mjx.fwd_acceleration(m, d)
    if d._impl.efc_J.size == 0:  # noqa: SLF001 - mirrors mjx.forward
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = mjx.solve(m, d)
    if m.opt.integrator == IntegratorType.EULER:
        return mjx.euler(m, d)
    if m.opt.integrator == IntegratorType.IMPLICITFAST:
        return mjx.implicit(m, d)
    raise NotImplementedError(f"integrator {m.opt.integrator} is not supported by the split step")


def point_jacobians(m, d, point, body: int):
    """((jacp, jacr), (jacp_dot, jacr_dot)), each (nv, 3), of a world point on ``body`` from ``d.cdof``,
    ``d.cdof_dot``, ``d.cvel`` and ``d.subtree_com`` (MJX's ``jac`` and exact ``jac_dot``); ``d`` may be any object
    with those fields (the C backend passes its own)."""
    return mjx.jac(m, d, point, body), _mjx_support.jac_dot(m, d, point, body)


def effector_kinematics(m, d, point, rot, body: int, n: int, mass, bias) -> ArmKinematics:
    """:class:`ArmKinematics` of the effector at world ``point`` (orientation ``rot``) on ``body``, its Jacobian and
    Jdot qdot from ``d``'s motion subspaces (:func:`point_jacobians`), the arm's first ``n`` DOFs; ``mass`` (n, n)
    and ``bias`` (n,) given by the backend. ``d`` needs cdof, cdof_dot, cvel, subtree_com, qpos, qvel."""
    (jacp, jacr), (jdp, jdr) = point_jacobians(m, d, point, body)  # (nv, 3) each
    jac = jnp.concatenate([jacp.T, jacr.T], axis=0)[:, :n]  # (6, n)
    jdot = jnp.concatenate([jdp.T, jdr.T], axis=0)[:, :n]
    qd = d.qvel[:n]
    twist = jac @ qd
    return ArmKinematics(pos=point, rot=rot, vel=twist[:3], omega=twist[3:], jac=jac, jdot_qdot=jdot @ qd, mass=mass,
                         bias=bias, q=d.qpos[:n], qd=qd)


def arm_kinematics(m, d, site: int, body: int, n: int) -> ArmKinematics:
    """Read the effector's kinematics and the arm's dynamics from ``d`` (positions and velocities computed).

    ``site``/``body``: the effector site and its body; ``n``: the arm's joints are the first n DOFs.
    """
    return effector_kinematics(m, d, d.site_xpos[site], d.site_xmat[site], body, n, mjx.full_m(m, d)[:n, :n],
                               (d.qfrc_bias - d.qfrc_passive)[:n])


def jacobians(m, d, site: int, body: int):
    """(jac (translation, rotation), jac_dot (translation, rotation), full mass matrix) after the forward pass,
    each Jacobian (nv, 3): for checks against C MuJoCo."""
    d = position_velocity_stage(m, d)
    return *point_jacobians(m, d, d.site_xpos[site], body), mjx.full_m(m, d)


def substeps_for(timestep: float, control_dt: float) -> int:
    """Physics steps per control step; a control_dt (a config's rollout.control_dt, a policy file's) that is not a
    whole multiple of the model's timestep is refused (rounded, the primitive and the physics would run at two
    rates) with a :class:`mjx_ballcup.config.ConfigError`."""
    from mjx_ballcup.config import ConfigError

    n = control_dt / timestep
    if round(n) < 1 or abs(n - round(n)) > 1e-6:
        raise ConfigError(f"control_dt {control_dt} s (--rollout.control-dt, or a policy file's) must be a whole "
                          f"multiple of the model's timestep {timestep} s")
    return int(round(n))


def make(m, timestep: float, control_dt: float, *, site: int, body: int, num_arm_dofs: int,
         reuse_kinematics: bool = True, drawn_model=None) -> Physics:
    """MJX behind :class:`mjx_ballcup.types.Physics` for the MJX model ``m``.

    ``reuse_kinematics=False`` runs a full ``mjx.step`` after the control law's kinematics (the benchmarks'
    baseline) instead of finishing the step already begun. ``drawn_model(m, draw)``: ``m`` with one rollout's drawn
    fields (:func:`mjx_ballcup.uncertainty.mjx_model`), for ``with_model``; None: no uncertain model.
    """
    kwargs = dict(site=site, body=body, num_arm_dofs=num_arm_dofs, reuse_kinematics=reuse_kinematics)
    substeps = substeps_for(timestep, control_dt)

    def prepare(d):
        return position_velocity_stage(m, d)

    def kinematics(dk):
        return arm_kinematics(m, dk, site, body, num_arm_dofs)

    def advance(d, dk, tau):
        if reuse_kinematics:  # the step continues from the stage the control law already computed
            d = finish_step(m, dk.replace(ctrl=tau))
        else:
            d = mjx.step(m, d.replace(ctrl=tau))
        if substeps > 1:
            d = jax.lax.fori_loop(0, substeps - 1, lambda _, x: mjx.step(m, x), d)
        return d

    friction_impl = {}  # friction mask -> the data layout of its constraint rows

    def with_model(draw):
        md = drawn_model(m, draw)
        phys = make(md, timestep, control_dt, **kwargs)
        mask = md._impl.dof_hasfrictionloss
        if np.array_equal(mask, m._impl.dof_hasfrictionloss):
            return phys
        # a drawn friction: constraint rows the nominal model has not, the start's constraint arrays sized for them
        # (MJX data of m with that mask, made once per mask; concrete numbers even when made inside a trace)
        if mask.tobytes() not in friction_impl:
            with jax.ensure_compile_time_eval():
                friction_impl[mask.tobytes()] = mjx.make_data(
                    m.tree_replace({"_impl.dof_hasfrictionloss": mask}))._impl
        impl = friction_impl[mask.tobytes()]
        return phys._replace(init=lambda d: d.replace(_impl=impl))

    return Physics(prepare=prepare, kinematics=kinematics, advance=advance, substeps=substeps, timestep=timestep,
                   with_model=None if drawn_model is None else with_model)

