"""Closed-loop rollouts: one ``lax.scan`` over control steps of policy -> OSC -> MJX substeps.

Each control step
  1. runs the position and velocity stages of MuJoCo's forward pass on the current state (kinematics,
     inertia, bias forces): the same computation ``mjx.step`` starts with;
  2. reads the observation (cup and ball state) and the OSC quantities from it;
  3. asks the policy for a cup target and turns it into joint torques (:mod:`mjx_ballcup.osc`);
  4. finishes that physics step (actuation, acceleration, constraint solver, integrator) without
     recomputing kinematics, then runs the remaining ``substeps - 1`` plain ``mjx.step`` calls holding
     the torques (zero-order hold).

This module knows no motor primitive: a policy is any pair of pure functions
``init_fn(params, obs) -> policy_state`` and ``step_fn(policy_state, obs, params) -> (policy_state,
CupTarget)``. One rollout is written for one instance; batches are a ``vmap`` at the call site
(:func:`batch_rollout`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx
from mujoco.mjx._src.types import IntegratorType

from mjx_ballcup import env as env_lib
from mjx_ballcup import osc


class Observation(NamedTuple):
    """What a policy sees at each control step (world frame)."""

    time: jax.Array  # () seconds since the start of the rollout
    cup_pos: jax.Array  # (3,)
    cup_vel: jax.Array  # (3,)
    ball_pos: jax.Array  # (3,)
    ball_vel: jax.Array  # (3,)


class Policy(NamedTuple):
    """A policy as two pure functions; ``params`` is any pytree (traced)."""

    init_fn: Callable[[Any, Observation], Any]
    step_fn: Callable[[Any, Observation, Any], tuple[Any, osc.CupTarget]]


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static sizes of a rollout (hashable; a change recompiles)."""

    control_dt: float = 0.01  # s, policy and OSC rate (100 Hz)
    horizon: int = 200  # control steps (2 s at 100 Hz)
    record_qpos: bool = False  # also return qpos per control step (for rendering)
    unroll: int = 1  # lax.scan unroll of the control loop (benchmarks/NOTES.md: no gain on this CPU)
    reuse_kinematics: bool = True  # False: a full mjx.step after the OSC's kinematics (benchmark baseline)

    def substeps(self, env: env_lib.BallCup) -> int:
        n = self.control_dt / env.timestep
        if self.horizon < 2:
            raise ValueError(f"horizon must be at least 2 control steps, got {self.horizon}")
        if self.unroll < 1:
            raise ValueError(f"unroll must be >= 1, got {self.unroll}")
        if round(n) < 1 or abs(n - round(n)) > 1e-6:
            raise ValueError(f"control_dt={self.control_dt} must be a positive multiple of the model's "
                             f"timestep {env.timestep}")
        return int(round(n))

    @property
    def duration(self) -> float:
        return self.horizon * self.control_dt


class Trajectory(NamedTuple):
    """Per-control-step record of one rollout (state at the start of each control step)."""

    time: jax.Array  # (T,)
    cup_pos: jax.Array  # (T, 3)
    cup_vel: jax.Array  # (T, 3)
    cup_rot: jax.Array  # (T, 3, 3)
    ball_pos: jax.Array  # (T, 3)
    ball_vel: jax.Array  # (T, 3)
    target_pos: jax.Array  # (T, 3) the policy's desired cup position
    torque: jax.Array  # (T, 7) applied joint torques
    qpos: jax.Array | None  # (T, nq) if RolloutConfig.record_qpos


def position_velocity_stage(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """The first half of ``mjx.step``: kinematics, inertia, collisions, constraints, bias forces."""
    return mjx.fwd_velocity(m, mjx.fwd_position(m, d))


def finish_step(m: mjx.Model, d: mjx.Data) -> mjx.Data:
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


def observe(env: env_lib.BallCup, d: mjx.Data, kin: osc.CupKinematics) -> Observation:
    b = env.ball_dof
    return Observation(time=d.time, cup_pos=kin.pos, cup_vel=kin.vel,
                       ball_pos=d.site_xpos[env.ball_site], ball_vel=d.qvel[b:b + 3])


def make_rollout(env: env_lib.BallCup, policy: Policy, config: RolloutConfig = RolloutConfig()):
    """Return ``rollout(params, data0, gains=OSCGains()) -> (Trajectory, final mjx.Data)`` for one instance.

    Pure and unjitted: jit and vmap it where it is used.
    """
    substeps = config.substeps(env)
    m = env.mjx_model
    n = env_lib.NUM_ARM_DOFS

    def control_step(carry, _, params, gains):
        d, pstate = carry
        dk = position_velocity_stage(m, d)
        kin = osc.cup_kinematics(env, m, dk)
        obs = observe(env, dk, kin)
        pstate, target = policy.step_fn(pstate, obs, params)
        tau = osc.osc_torque(env, kin, dk.qpos[:n], dk.qvel[:n], target, gains)
        if config.reuse_kinematics:  # the step continues from the stage the OSC already computed
            d = finish_step(m, dk.replace(ctrl=tau))
        else:
            d = mjx.step(m, d.replace(ctrl=tau))
        if substeps > 1:
            d = jax.lax.fori_loop(0, substeps - 1, lambda _, x: mjx.step(m, x), d)
        rec = Trajectory(time=obs.time, cup_pos=obs.cup_pos, cup_vel=obs.cup_vel, cup_rot=kin.rot,
                         ball_pos=obs.ball_pos, ball_vel=obs.ball_vel, target_pos=target.pos, torque=tau,
                         qpos=d.qpos if config.record_qpos else None)
        return (d, pstate), rec

    def rollout(params, data0: mjx.Data, gains: osc.OSCGains = osc.OSCGains()):
        d = position_velocity_stage(m, data0)
        obs0 = observe(env, d, osc.cup_kinematics(env, m, d))
        pstate = policy.init_fn(params, obs0)
        (d, _), traj = jax.lax.scan(lambda c, x: control_step(c, x, params, gains), (data0, pstate), None,
                                    length=config.horizon, unroll=config.unroll)
        return traj, d

    return rollout


def batch_rollout(rollout_fn, params, data0, gains=osc.OSCGains(), *, params_axis=0, data_axis=0):
    """vmap ``rollout_fn`` over a batch of parameters and/or initial states (axis None = shared)."""
    return jax.vmap(lambda p, d: rollout_fn(p, d, gains), in_axes=(params_axis, data_axis))(params, data0)


def map_batch(single_fn, *args, sharding: jax.sharding.NamedSharding | None = None, chunk_size: int = 256):
    """Apply ``single_fn`` (written for one instance) over the leading axis of ``args``.

    The batch is split over the devices of ``sharding`` with ``shard_map`` (one shard per device), and
    each device runs its shard as a ``vmap`` if it holds at most ``chunk_size`` instances, else as a
    ``lax.map`` over equal vmapped chunks of at most ``chunk_size``. Measured on this 2-core CPU: a vmap of 512 per
    device on 2 host devices never finished (all threads idle), while chunks of 256 run; one device
    ran 1024 in one vmap. Results equal the plain vmap (chunking changes no arithmetic per instance).
    """
    def local(*xs):
        b = jax.tree.leaves(xs)[0].shape[0]
        if b <= chunk_size:
            return jax.vmap(single_fn)(*xs)
        chunk = max(c for c in range(1, chunk_size + 1) if b % c == 0)  # equal chunks, at most chunk_size
        return jax.lax.map(lambda x: single_fn(*x), xs, batch_size=chunk)

    if sharding is None or sharding.mesh.size == 1:
        return local(*args)
    n = sharding.mesh.size
    b = jax.tree.leaves(args)[0].shape[0]
    if b % n:
        raise ValueError(f"batch {b} does not split over {n} devices")
    spec = jax.sharding.PartitionSpec(*sharding.mesh.axis_names)
    # check_vma=False: MJX's solver scans start from unvarying constants
    return jax.shard_map(local, mesh=sharding.mesh, in_specs=spec, out_specs=spec, check_vma=False)(*args)


def batch_sharding(num_devices: int | None = None) -> jax.sharding.NamedSharding:
    """A sharding that splits the leading (batch) axis over the first ``num_devices`` JAX devices.

    On the CPU, one XLA device keeps about one core busy: ask for several host devices first
    (:func:`mjx_ballcup._xla.set_host_device_count`, before jax initialises), then ``jax.device_put`` the
    batch with this sharding; a jitted vmapped rollout then runs one shard per device.
    """
    devices = jax.devices()
    n = len(devices) if num_devices is None else int(num_devices)
    if not 1 <= n <= len(devices):
        raise ValueError(f"asked for {n} devices, {len(devices)} available")
    mesh = jax.sharding.Mesh(np.array(devices[:n]), ("batch",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))


def signals(env: env_lib.BallCup, traj: Trajectory, alpha=10000.0) -> env_lib.TaskSignals:
    """Task signals of one trajectory (vmap for a batch)."""
    return env_lib.task_signals(env, traj.cup_pos, traj.cup_rot, traj.ball_pos, traj.ball_vel, alpha)


def hold_policy(env: env_lib.BallCup) -> Policy:
    """Hold the cup at its home position (a fixed policy for tests and benchmarks)."""
    home = jnp.asarray(env.cup_home_pos)
    zero = jnp.zeros(3)
    return Policy(init_fn=lambda params, obs: (),
                  step_fn=lambda s, obs, params: (s, osc.CupTarget(home + params, zero, zero)))


def circle_policy(env: env_lib.BallCup, radius: float = 0.05, period: float = 1.0) -> Policy:
    """The cup on a vertical circle (x-z plane) through its home position; params: () radius scale."""
    home = jnp.asarray(env.cup_home_pos)
    w = 2 * jnp.pi / period

    def step_fn(s, obs, params):
        r = radius * params
        t = obs.time
        # a circle centred at home - (r, 0, 0), through home at t = 0
        pos = home + r * jnp.array([jnp.cos(w * t) - 1.0, 0.0, jnp.sin(w * t)])
        vel = r * w * jnp.array([-jnp.sin(w * t), 0.0, jnp.cos(w * t)])
        acc = -r * w**2 * jnp.array([jnp.cos(w * t), 0.0, jnp.sin(w * t)])
        return s, osc.CupTarget(pos, vel, acc)

    return Policy(init_fn=lambda params, obs: (), step_fn=step_fn)
