"""Closed-loop rollouts: one ``lax.scan`` over control steps of policy -> operational-space law -> physics.

Each control step
  1. lets the physics backend compute the current state's kinematics and dynamics (``Physics.prepare``,
     ``Physics.kinematics``);
  2. asks the task for the policy's observation (``Task.observe``);
  3. asks the policy for an effector target and turns it into joint torques (:func:`mjx_ballcup.osc.osc_torque`
     over the task's :class:`~mjx_ballcup.types.Arm`);
  4. lets the backend finish the step and hold the torques for its remaining substeps (``Physics.advance``);
  5. keeps the task's record of the step (``Task.record``).

This module knows no task, no motor primitive and no simulator: only the interfaces of
:mod:`mjx_ballcup.types`. One rollout is written for one instance; batches are a ``vmap`` at the call site
(:func:`batch_rollout`, :func:`map_batch`).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from mjx_ballcup import osc
from mjx_ballcup.types import Physics, Policy, Task


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static sizes of a rollout (hashable; a change recompiles)."""

    control_dt: float = 0.01  # s, policy and OSC rate (100 Hz)
    horizon: int = 200  # control steps (2 s at 100 Hz)
    unroll: int = 1  # lax.scan unroll of the control loop (docs/benchmarks.md: no gain on this CPU)

    def __post_init__(self):
        if self.horizon < 2:
            raise ValueError(f"horizon must be at least 2 control steps, got {self.horizon}")
        if self.unroll < 1:
            raise ValueError(f"unroll must be >= 1, got {self.unroll}")
        if not self.control_dt > 0:
            raise ValueError(f"control_dt must be positive, got {self.control_dt}")

    @property
    def duration(self) -> float:
        return self.horizon * self.control_dt


def make_rollout(physics: Physics, task: Task, policy: Policy, config: RolloutConfig = RolloutConfig()):
    """Return ``rollout(params, data0, gains=OSCGains(), model=None) -> (records stacked over steps, final data)``;
    ``model``: the rollout's drawn model (:class:`mjx_ballcup.uncertainty.ModelDraw`, ``Physics.with_model``), None
    for the nominal one.

    One instance, pure and unjitted: jit and vmap it where it is used.
    """

    def control_step(phys, carry, params, gains):
        d, pstate = carry
        dk = phys.prepare(d)
        kin = phys.kinematics(dk)
        obs = task.observe(dk, kin)
        pstate, target = policy.step_fn(pstate, obs, params)
        tau = osc.osc_torque(task.arm, kin, target, gains)
        d = phys.advance(d, dk, tau)
        return (d, pstate), task.record(obs, kin, target, tau, d)

    def rollout(params, data0, gains: osc.OSCGains = osc.OSCGains(), model=None):
        phys = physics if model is None else physics.with_model(model)
        if phys.init is not None:
            data0 = phys.init(data0)
        d = phys.prepare(data0)
        pstate = policy.init_fn(params, task.observe(d, phys.kinematics(d)))
        (d, _), traj = jax.lax.scan(lambda c, _: control_step(phys, c, params, gains), (data0, pstate), None,
                                    length=config.horizon, unroll=config.unroll)
        return traj, d

    return rollout


def batch_rollout(rollout_fn, params, data0, gains=osc.OSCGains(), *, params_axis=0, data_axis=0):
    """vmap ``rollout_fn`` over a batch of parameters and/or initial states (axis None = shared)."""
    return jax.vmap(lambda p, d: rollout_fn(p, d, gains), in_axes=(params_axis, data_axis))(params, data0)


def map_batch(single_fn, *args, shared=(), sharding: jax.sharding.NamedSharding | None = None,
              chunk_size: int = 256):
    """Apply ``single_fn`` (written for one instance) over the leading axis of ``args``.

    ``shared`` (a tuple) goes to every instance whole, first: ``single_fn(*shared, *instance_args)``; pass the
    program's own arguments that every instance uses there rather than closing over them (over several processes a
    closed-over argument would carry the global devices' layout into the per-device program).
    The batch is split over the devices of ``sharding`` with ``shard_map`` (one shard per device), and
    each device runs its shard as a ``vmap`` if it holds at most ``chunk_size`` instances, else as a
    ``lax.map`` over equal vmapped chunks of at most ``chunk_size``. Measured on this 2-core CPU: a vmap of 512 per
    device on 2 host devices never finished (all threads idle), while chunks of 256 run; one device
    ran 1024 in one vmap. Results equal the plain vmap (chunking changes no arithmetic per instance).
    """
    shared = tuple(shared)

    def local(common, *xs):
        fn = functools.partial(single_fn, *common)
        b = jax.tree.leaves(xs)[0].shape[0]
        if b <= chunk_size:
            return jax.vmap(fn)(*xs)
        chunk = max(c for c in range(1, chunk_size + 1) if b % c == 0)  # equal chunks, at most chunk_size
        return jax.lax.map(lambda x: fn(*x), xs, batch_size=chunk)

    if sharding is None or sharding.mesh.size == 1:
        return local(shared, *args)
    n = sharding.mesh.size
    b = jax.tree.leaves(args)[0].shape[0]
    if b % n:
        raise ValueError(f"batch {b} does not split over {n} devices")
    spec = jax.sharding.PartitionSpec(*sharding.mesh.axis_names)
    # check_vma=False: MJX's solver scans start from unvarying constants
    return jax.shard_map(local, mesh=sharding.mesh, in_specs=(jax.sharding.PartitionSpec(),) + (spec,) * len(args),
                         out_specs=spec, check_vma=False)(shared, *args)


def batch_sharding(num_devices: int | None = None) -> jax.sharding.NamedSharding:
    """A sharding that splits the leading (batch) axis over the first ``num_devices`` JAX devices.

    On the CPU, one XLA device keeps about one core busy: ask for several host devices first
    (:func:`mjx_ballcup.setup_host_devices`, before jax initialises), then ``jax.device_put`` the
    batch with this sharding; a jitted vmapped rollout then runs one shard per device.
    """
    devices = jax.devices()
    n = len(devices) if num_devices is None else int(num_devices)
    if not 1 <= n <= len(devices):
        raise ValueError(f"asked for {n} devices, {len(devices)} available")
    mesh = jax.sharding.Mesh(np.array(devices[:n]), ("batch",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))


def sharding_for(batch: int) -> jax.sharding.NamedSharding | None:
    """All devices when ``batch`` splits evenly over more than one, else None (one device)."""
    n = len(jax.devices())
    return batch_sharding(n) if n > 1 and batch % n == 0 else None
