"""C MuJoCo inside ``jax.jit`` for any MuJoCo model: ``step(state, ctrl) -> state`` over batched state rows.

::

    import jax
    jax.config.update("jax_enable_x64", True)       # the rows are float64 (or: with jax.enable_x64(True): ...)
    from mjx_ballcup.physics import cstep

    step = cstep.make_step(mj_model, nstep=1)       # nstep calls of mj_step per call
    state = cstep.get_state(mj_model, mj_data)      # (nstate,) float64: mj_getState(..., mjSTATE_INTEGRATION)
    state = jax.jit(step)(state, ctrl)              # under jit, vmap (any batch shape) and lax.scan

A state is MuJoCo's ``mjSTATE_INTEGRATION`` row (time, qpos, qvel, act, the solver's warm start, ctrl, applied
forces, mocap, ...: everything ``mj_step`` reads), so a call continues exactly where ``mj_step`` on an ``MjData``
holding that state would: per row, ``mj_setState``, the controls, ``nstep`` calls of ``mj_step``, ``mj_getState``.
The rows are stepped by the native XLA FFI handler of :mod:`mjx_ballcup.physics.c_ffi` on its own threads (one per
logical CPU by default) with no Python in the loop: the row is the whole interface, so an instance's result
depends on its own row and controls only, never on the batch or the threads (bit for bit equal to ``mj_step``;
``tests/test_cstep.py``). A row that MuJoCo finds unstable (a bad qpos, qvel or qacc warning, after which MuJoCo
resets the data) comes back as NaN everywhere instead of silently reset.

``make_step`` copies the model: later changes to ``mj_model`` do not reach a step made before them (make another).
The step has no derivative. float64 is required (the rows are MuJoCo's own numbers; float32 would lose the state
between calls): without ``jax_enable_x64`` a float32 row is refused with a message saying so. MuJoCo's profiling
timers stay as the process has them: the mujoco wheel's wall-clock timer callback is a large share of a small
model's step (:func:`mjx_ballcup.physics.c.quiet_timers` switches it off, as the task's C physics does).
"""

from __future__ import annotations

import copy
import threading
from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

SIG = int(mujoco.mjtState.mjSTATE_INTEGRATION)
_MODELS: dict[int, mujoco.MjModel] = {}  # the copies the native step holds, by content key, alive for the process
_LOCK = threading.Lock()


def state_size(mj_model: mujoco.MjModel) -> int:
    """The length of one state row."""
    return int(mujoco.mj_stateSize(mj_model, SIG))


def get_state(mj_model: mujoco.MjModel, mj_data: mujoco.MjData) -> np.ndarray:
    """``mj_data``'s state as one row, (nstate,) float64."""
    row = np.empty(state_size(mj_model), np.float64)
    mujoco.mj_getState(mj_model, mj_data, row, SIG)
    return row


def set_state(mj_model: mujoco.MjModel, mj_data: mujoco.MjData, state) -> None:
    """Write one row (from :func:`get_state` or a step) into ``mj_data`` (then ``mj_forward`` for its derived
    quantities)."""
    row = np.asarray(state, np.float64)
    if row.shape != (state_size(mj_model),):
        raise ValueError(f"cstep.set_state: a row of {state_size(mj_model)} numbers is needed, got shape {row.shape}")
    mujoco.mj_setState(mj_model, mj_data, np.ascontiguousarray(row), SIG)


def ctrl_slice(mj_model: mujoco.MjModel) -> slice:
    """Where the controls sit in a row (the components come in ``mjtState``'s bit order)."""
    start = sum(int(mujoco.mj_stateSize(mj_model, bit)) for bit in (1 << k for k in range(SIG.bit_length()))
                if bit < int(mujoco.mjtState.mjSTATE_CTRL) and SIG & bit)
    return slice(start, start + mj_model.nu)


def make_step(mj_model: mujoco.MjModel, nstep: int = 1, *, threads: int | None = None) -> Callable:
    """A jittable, vmappable ``step(state, ctrl=None) -> state``: ``nstep`` calls of ``mj_step`` per row.

    ``state``: (..., nstate) float64 rows; ``ctrl``: (..., nu), broadcast against the rows' batch shape, held for
    the ``nstep`` steps; ``None`` steps with the controls the rows hold. ``threads``: native threads per call
    (default one per logical CPU)."""
    from mjx_ballcup.physics import c_ffi
    from mjx_ballcup.physics.c import default_threads

    if not isinstance(mj_model, mujoco.MjModel):
        raise TypeError(f"cstep.make_step: an mujoco.MjModel is needed, got {type(mj_model).__name__}")
    if isinstance(nstep, bool) or not isinstance(nstep, (int, np.integer)) or nstep < 1:
        raise ValueError(f"cstep.make_step: nstep must be a whole number >= 1, got {nstep!r}")
    threads = default_threads() if threads is None else threads
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ValueError(f"cstep.make_step: threads must be a whole number >= 1, got {threads!r}")
    model = copy.copy(mj_model)
    with _LOCK:
        key = c_ffi.model_key(model)
        model = _MODELS.setdefault(key, model)
    c_ffi.register_model(model)
    nstate, nu, where = state_size(model), model.nu, ctrl_slice(model)

    def step(state, ctrl=None):
        state = jnp.asarray(state)
        if state.dtype != jnp.float64:
            raise TypeError(f"cstep: the state rows must be float64, got {state.dtype}"
                            + ("" if jax.config.jax_enable_x64 else " (turn on jax_enable_x64: "
                               "jax.config.update('jax_enable_x64', True) or `with jax.enable_x64(True):`)"))
        if state.ndim < 1 or state.shape[-1] != nstate:
            raise ValueError(f"cstep: the state rows must end in {nstate} numbers (this model's mjSTATE_INTEGRATION "
                             f"size), got shape {state.shape}")
        ctrl = state[..., where] if ctrl is None else jnp.asarray(ctrl, jnp.float64)
        if ctrl.ndim < 1 or ctrl.shape[-1] != nu:
            raise ValueError(f"cstep: the controls must end in {nu} numbers (this model's nu), got shape "
                             f"{ctrl.shape}")
        try:
            batch = jnp.broadcast_shapes(state.shape[:-1], ctrl.shape[:-1])
        except ValueError:
            raise ValueError(f"cstep: the controls' batch shape {ctrl.shape[:-1]} does not broadcast against the "
                             f"rows' {state.shape[:-1]}") from None
        state, ctrl = jnp.broadcast_to(state, batch + (nstate,)), jnp.broadcast_to(ctrl, batch + (nu,))
        call = jax.ffi.ffi_call(c_ffi.GENERIC_TARGET, jax.ShapeDtypeStruct(batch + (nstate,), jnp.float64),
                                vmap_method="broadcast_all")  # under vmap the handler sees the whole batch
        return call(state, ctrl, model=np.int64(key), nstep=np.int64(nstep), nthread=np.int64(threads))

    return step
