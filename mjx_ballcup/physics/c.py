"""C MuJoCo as the physics backend, reached from inside the compiled rollout once per control step.

The policy, the task and the operational-space law stay in JAX (float32, batched by ``vmap``); the physics is C
MuJoCo in float64, stepped on native threads (the engines below).
One callback per control step takes the batch's states and torques and, per instance, holds the torques for
``substeps`` calls of ``mj_step``, then computes the position and velocity stages at the new state (``mj_step1``'s
stages, ``mjSTAGE_VEL``). A persistent batch continues the next call's first step from those stages, so the
control law's kinematics cost nothing extra: this is the split step (``mj_step1`` -> law -> ``mj_step2``) of the
NumPy/C reference loop (:mod:`mjx_ballcup.reference`), batched. Building it switches off the wall-clock timer
callback the mujoco wheel installs (:func:`quiet_timers`: a large share of this model's step, no effect on the
numbers).

What the control law reads comes back from the same call: the sites' poses, the bias and passive forces, the
inertia (MuJoCo's CSR ``M``, scattered into the dense arm block in JAX) and the motion subspaces ``cdof``,
``cdof_dot``, ``cvel``, ``subtree_com``, from which JAX forms the effector's Jacobian and Jdot with MJX's own
formulas (:func:`mjx_ballcup.physics.mjx.effector_kinematics`) in float32; :func:`check_kinematics` holds them against
``mj_jacSite``, ``mj_jacDot`` and ``mj_fullM``.

The state travels through the JAX program bit for bit: MuJoCo's ``mjSTATE_INTEGRATION`` row (time, qpos, qvel,
the solver's warm start, ...) as float64 viewed as uint32 pairs (:class:`CData` ``.bits``), so a control step
continues exactly where the last one ended, and an instance's physics depends on its own state and torques only,
not on the batch, the thread count or which device calls. A simulation that MuJoCo finds unstable (a bad qpos,
qvel or qacc: C MuJoCo then silently resets it) comes back as NaN, which the task counts as diverged, as MJX's NaN.

Two engines answer the control step, with the same numbers: ``"ffi"`` (:mod:`mjx_ballcup.physics.c_ffi`), a native
XLA FFI handler stepping the batch on its own threads with no Python in the loop, and ``"python"``, MuJoCo's
``mujoco.batch`` reached through ``jax.pure_callback``. :func:`engine` chooses (``MJX_BALLCUP_C_ENGINE``: ``auto``,
the default, takes ``ffi`` where it builds and says so otherwise; ``ffi``; ``python``). The start state's stages
come from the same engine (the native one: a second handler, so a program with the native engine holds no Python
callback and JAX's persistent compilation cache keeps it).

Under ``vmap`` either engine sees the whole batch (``vmap_method="broadcast_all"``). Sharded over several host
devices of one process (:func:`mjx_ballcup.rollout.map_batch`; not used, :func:`mjx_ballcup.physics.shardable`) each
device calls with its shard: the Python engine on a batch of its own from a free list; the native engine one call at
a time per model (a probe at B = 512 over two devices finished, at half the speed of one device). Over several
processes of one device each, every process's native engine steps its own shard on its own threads.
"""

from __future__ import annotations

import os
import threading
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_ballcup.types import ArmKinematics, Physics

_BAD_WARNINGS = [int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQVEL),
                 int(mujoco.mjtWarning.mjWARN_BADQACC)]
_OUTPUTS = ("site_xpos", "site_xmat", "cdof", "cdof_dot", "cvel", "subtree_com", "M", "qfrc_bias", "qfrc_passive")


class CData(NamedTuple):
    """The C backend's state of one instance and what the control law reads at it (computed in C, float64)."""

    bits: jax.Array  # (2 * nstate,) uint32: the mjSTATE_INTEGRATION row as float64, exactly
    time: jax.Array  # () float32
    qpos: jax.Array  # (nq,)
    qvel: jax.Array  # (nv,)
    site_xpos: jax.Array  # (nsite, 3)
    site_xmat: jax.Array  # (3, 3) the effector site's orientation
    cdof: jax.Array  # (nv, 6)
    cdof_dot: jax.Array  # (nv, 6)
    cvel: jax.Array  # (nbody, 6)
    subtree_com: jax.Array  # (nbody, 3)
    mass_csr: jax.Array  # (nC,) MuJoCo's sparse inertia M
    bias: jax.Array  # (nv,) qfrc_bias - qfrc_passive


ENGINES = ("auto", "ffi", "python")
ENGINE_ENV = "MJX_BALLCUP_C_ENGINE"
_ENGINE: dict = {}
_LOCK = threading.Lock()


def engine(name: str | None = None) -> str:
    """The engine ``name`` (default: ``$MJX_BALLCUP_C_ENGINE``, else ``auto``) stands for: ``"ffi"`` or ``"python"``.

    ``auto`` builds and registers the native handler once per process and falls back to ``"python"`` with a
    warning naming the reason; ``ffi`` raises :class:`mjx_ballcup.physics.c_ffi.BuildError` where it cannot build."""
    name = os.environ.get(ENGINE_ENV, "auto") if name is None else name
    if name not in ENGINES:
        raise ValueError(f"unknown C backend engine {name!r} (from {ENGINE_ENV} or the caller); known: "
                         f"{', '.join(ENGINES)}")
    if name == "python":
        return name
    from mjx_ballcup.physics import c_ffi

    if name == "ffi":
        c_ffi.register()
        return name
    if "auto" not in _ENGINE:
        try:
            c_ffi.register()
            _ENGINE["auto"] = "ffi"
        except c_ffi.BuildError as e:
            import warnings

            warnings.warn(f"the C backend's native step is not available, using the Python host (the same numbers, "
                          f"slower): {e}", RuntimeWarning, stacklevel=2)
            _ENGINE["auto"] = "python"
    return _ENGINE["auto"]


TIMERS_ENV = "MJX_BALLCUP_MUJOCO_TIMERS"
_TIMERS: dict = {}


def _mjcb_time():
    import ctypes

    from mjx_ballcup.physics import c_ffi

    return ctypes.c_void_p.in_dll(ctypes.CDLL(c_ffi.mujoco_paths()[2]), "mjcb_time")


def quiet_timers() -> bool:
    """Switch MuJoCo's internal timers (``mjData.timer``, profiling only) off in this process, as the C library has
    them by default, unless ``$MJX_BALLCUP_MUJOCO_TIMERS`` is 1; returns whether they are off. The mujoco wheel's
    Python bindings install a wall-clock timer callback on import (``mjcb_time``, mujoco#2354), which every
    ``mj_step`` calls at each of its stages, in every engine, ``mujoco.rollout`` included: this model's open loop
    took 0.822 s with it, 0.691 s without (``benchmarks/results/end_to_end/c_breakdown/``). The timers feed
    ``mjData.timer`` only, never the simulation: every state is the same bit for bit (``tests/test_physics_c.py``).
    Idempotent; :func:`restore_timers` puts the callback back."""
    if os.environ.get(TIMERS_ENV) == "1":
        return False
    with _LOCK:
        if "callback" not in _TIMERS:
            ptr = _mjcb_time()
            _TIMERS["callback"], ptr.value = ptr.value, None
    return True


def restore_timers() -> None:
    """Put back the timer callback :func:`quiet_timers` took (no-op where it took none)."""
    with _LOCK:
        if "callback" in _TIMERS:
            _mjcb_time().value = _TIMERS.pop("callback")


def default_threads() -> int:
    """Threads per physics call: one per logical CPU."""
    return os.cpu_count() or 1


def dense_index(mj_model) -> np.ndarray:
    """(nv, nv) index into MuJoCo's CSR inertia ``M`` (lower triangle, rows ``M_rowadr``), -1 for a structural zero."""
    nv = mj_model.nv
    idx = -np.ones((nv, nv), np.int32)
    for i in range(nv):
        for k in range(mj_model.M_rowadr[i], mj_model.M_rowadr[i] + mj_model.M_rownnz[i]):
            j = mj_model.M_colind[k]
            idx[i, j] = idx[j, i] = k
    return idx


class _Host:
    """The host side for one model: free batches per size, the state layout; shared by every program."""

    def __init__(self, mj_model, site: int, substeps: int, threads: int):
        self.m = mj_model
        self.site, self.substeps, self.threads = site, substeps, threads
        self.nstate = mujoco.mj_stateSize(mj_model, int(mujoco.mjtState.mjSTATE_INTEGRATION))
        self._free: dict[int, list] = {}
        self._lock = threading.Lock()

    def _acquire(self, nsim: int):
        from mujoco import batch as mjbatch

        with self._lock:
            free = self._free.setdefault(nsim, [])
            if free:
                return free.pop()
        b = mjbatch.Batch(self.m, nsim, nthread=self.threads, persistent=True)
        b.reset(stage=int(mujoco.mjtStage.mjSTAGE_NONE))
        return b

    def _release(self, b) -> None:
        with self._lock:
            self._free[b.nsim].append(b)

    def run(self, state: np.ndarray | None, tau: np.ndarray | None, start=None):
        """One call on a batch: ``state`` (B, nstate) rows and ``tau`` (B, nu) -> step; or ``start`` (time, qpos,
        qvel, warm) -> the stages at the start state. Returns (state rows, outputs), float64 copies."""
        nsim = (state if state is not None else start[1]).shape[0]
        b = self._acquire(nsim)
        try:
            # counted afresh each call: MuJoCo's reset after an instability clears the counts it had, so a count
            # compared with the one before could come back equal (a NaN row re-entering would then pass as reset)
            b.warning[:, _BAD_WARNINGS, 1] = 0
            vel = int(mujoco.mjtStage.mjSTAGE_VEL)
            if start is not None:
                b.state[:] = 0.0
                for name, value in zip(("time", "qpos", "qvel", "qacc_warmstart"), start, strict=True):
                    b.bind(name)[:] = value
                b.forward(stage=vel)
            else:
                b.state[:] = state
                b.bind("ctrl")[:] = tau
                b.step(nstep=self.substeps, stage=vel)
            rows = b.state.copy()
            outs = [b.bind(name).copy() for name in _OUTPUTS]
            bad = np.any(b.warning[:, _BAD_WARNINGS, 1] > 0, axis=1)
        finally:
            self._release(b)
        if bad.any():  # MuJoCo reset these after an instability: report them as diverged, as MJX's NaN
            rows[bad] = np.nan
            for o in outs:
                o[bad] = np.nan
        return rows, outs


_HOSTS: dict = {}


def host_for(mj_model, site: int, substeps: int, threads: int | None = None) -> _Host:
    """One host side per (model, site, substeps, threads): its batches outlive the programs that call them."""
    threads = default_threads() if threads is None else int(threads)
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    key = (id(mj_model), site, substeps, threads)
    if key not in _HOSTS:
        _HOSTS[key] = _Host(mj_model, site, substeps, threads)
    return _HOSTS[key]


def make(mj_model, mjx_model, timestep: float, control_dt: float, *, site: int, body: int, num_arm_dofs: int,
         threads: int | None = None, engine_name: str | None = None, model_fields=None) -> Physics:
    """C MuJoCo behind :class:`mjx_ballcup.types.Physics` (``mjx_model``: only its static tree, for the Jacobians);
    ``engine_name``: see :func:`engine`. ``model_fields``: (the string's tendon, the ball's body) that a drawn model
    (:mod:`mjx_ballcup.uncertainty`) changes, for ``with_model`` (native engine only); None: no uncertain model."""
    from mjx_ballcup.physics.mjx import effector_kinematics, substeps_for

    substeps = substeps_for(timestep, control_dt)
    quiet_timers()
    host = host_for(mj_model, site, substeps, threads)
    native = engine(engine_name) == "ffi"
    if native:
        from mjx_ballcup.physics import c_ffi

        model_key = c_ffi.register_model(mj_model)  # the program names the model by its content, not its address
    m, n = mj_model, num_arm_dofs
    nq, nv, nstate = m.nq, m.nv, host.nstate
    arm_index = dense_index(m)[:n, :n]
    if np.any(arm_index < 0):
        arm_index = np.where(arm_index < 0, m.nC, arm_index)  # structural zeros read a padded 0

    def pack(batch_shape, rows, outs):
        xpos, xmat, cdof, cdof_dot, cvel, subtree_com, mass, qfrc_bias, qfrc_passive = outs
        f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
        res = (np.ascontiguousarray(rows).view(np.uint32), f32(rows[:, 0]), f32(rows[:, 1:1 + nq]),
               f32(rows[:, 1 + nq:1 + nq + nv]), f32(xpos), f32(xmat[:, site].reshape(-1, 3, 3)), f32(cdof),
               f32(cdof_dot), f32(cvel), f32(subtree_com), f32(mass), f32(qfrc_bias - qfrc_passive))
        return tuple(r.reshape(batch_shape + r.shape[1:]) for r in res)

    def host_init(time, qpos, qvel, warm):
        batch_shape = qpos.shape[:-1]
        f64 = lambda a, k: np.asarray(a, np.float64).reshape((-1,) + k)  # noqa: E731
        return pack(batch_shape, *host.run(None, None, (f64(time, ()), f64(qpos, (nq,)), f64(qvel, (nv,)),
                                                         f64(warm, (nv,)))))

    def host_step(bits, tau):
        batch_shape = bits.shape[:-1]
        state = np.ascontiguousarray(bits).reshape(-1, 2 * nstate).view(np.float64)
        return pack(batch_shape, *host.run(state, np.asarray(tau, np.float64).reshape(-1, m.nu)))

    s = lambda *shape, dt=jnp.float32: jax.ShapeDtypeStruct(shape, dt)  # noqa: E731
    shapes = CData(bits=s(2 * nstate, dt=jnp.uint32), time=s(), qpos=s(nq), qvel=s(nv), site_xpos=s(m.nsite, 3),
                   site_xmat=s(3, 3), cdof=s(nv, 6), cdof_dot=s(nv, 6), cvel=s(m.nbody, 6),
                   subtree_com=s(m.nbody, 3), mass_csr=s(m.nC), bias=s(nv))

    def callback(fn, *args):
        return CData(*jax.pure_callback(fn, tuple(shapes), *args, vmap_method="broadcast_all"))

    def init(d, drawn=None, nfriction=0, ncup=0):
        if isinstance(d, CData):
            return d
        if native:  # no Python in the program: JAX's persistent cache keeps it
            start = tuple(jnp.asarray(x, jnp.float32) for x in (d.time, d.qpos, d.qvel, d.qacc_warmstart))
            attrs = dict(model=np.int64(model_key), site=np.int64(site), nthread=np.int64(host.threads))
            if drawn is None:
                return CData(*jax.ffi.ffi_call(c_ffi.START_TARGET, tuple(shapes), vmap_method="broadcast_all")(
                    *start, **attrs))
            return CData(*jax.ffi.ffi_call(c_ffi.START_MODEL_TARGET, tuple(shapes), vmap_method="broadcast_all")(
                *start, drawn, **attrs, **fields, nfriction=np.int64(nfriction), ncup=np.int64(ncup)))
        return callback(host_init, d.time, d.qpos, d.qvel, d.qacc_warmstart)

    def kinematics(d: CData) -> ArmKinematics:
        mass = jnp.concatenate([d.mass_csr, jnp.zeros((1,), d.mass_csr.dtype)])[arm_index]
        return effector_kinematics(mjx_model, d, d.site_xpos[site], d.site_xmat, body, n, mass, d.bias[:n])

    def native_step(bits, tau, drawn=None, nfriction=0, ncup=0):
        attrs = dict(model=np.int64(model_key), substeps=np.int64(substeps), site=np.int64(site),
                     nthread=np.int64(host.threads))
        if drawn is None:
            call = jax.ffi.ffi_call(c_ffi.TARGET, tuple(shapes), vmap_method="broadcast_all")
            return CData(*call(bits, tau.astype(jnp.float32), **attrs))
        call = jax.ffi.ffi_call(c_ffi.STEP_MODEL_TARGET, tuple(shapes), vmap_method="broadcast_all")
        return CData(*call(bits, tau.astype(jnp.float32), drawn, **attrs, **fields, nfriction=np.int64(nfriction),
                           ncup=np.int64(ncup)))

    def advance(d, dk, tau):
        return native_step(dk.bits, tau) if native else callback(host_step, dk.bits, tau)

    fields = None if model_fields is None else dict(tendon=np.int64(model_fields[0]), ball=np.int64(model_fields[1]),
                                                     ndamping=np.int64(n), cup=np.int64(body))

    def with_model(draw):
        if not native:
            raise ValueError("an uncertain model (task.string_length_std, ...) on the C backend needs its native "
                             f"engine (ffi; {ENGINE_ENV} or the caller chose python), or the MJX backend")
        from mjx_ballcup import uncertainty

        # (the friction after the damping, the cup after them)
        drawn, nf, nc = uncertainty.values(draw), 0 if draw.friction is None else n, 0 if draw.cup_scale is None else 4
        init_drawn = lambda d: init(d, drawn, nf, nc)  # noqa: E731
        return Physics(prepare=init_drawn, kinematics=kinematics,
                       advance=lambda d, dk, tau: native_step(dk.bits, tau, drawn, nf, nc), substeps=substeps,
                       timestep=timestep, init=init_drawn)

    return Physics(prepare=init, kinematics=kinematics, advance=advance, substeps=substeps, timestep=timestep,
                   init=init, with_model=None if fields is None else with_model)
