"""Helpers the benchmark scripts share: provenance of a row, markdown tables, ahead-of-time timing."""

from __future__ import annotations

import os
import time

# the shipped learned coupling (mjx_ballcup/data/policies/), the policy the C backend's and the OSC law's benchmarks run
LEARNED_POLICY = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "policies", "robust_learned.npz")


def machine_meta(jax, mujoco, args):
    """Machine, versions, devices, XLA flags and the script's settings (with mjx_ballcup.provenance.meta)."""
    from mjx_ballcup import provenance

    meta = provenance.meta() | dict(settings={k: v for k, v in vars(args).items() if k != "out"})
    try:
        with open("/proc/cpuinfo") as f:
            meta["cpu_model"] = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return meta


def best_of(fn, repeats):
    """(first call s, best of ``repeats`` later calls s) of ``fn()``: the first compiles or warms, the rest time."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return first, min(times)


def open_loop_inputs(m, d0, torque, substeps: int):
    """``mujoco.rollout``'s initial states (full physics rows) from the batch of starts ``d0`` and its controls:
    ``torque`` (B, T, nu) per control step held for ``substeps`` physics steps, float64. MuJoCo's timers are
    switched off as the C backend runs (:func:`mjx_ballcup.physics.c.quiet_timers`), so the floor's physics is
    the backend's."""
    import mujoco
    import numpy as np

    from mjx_ballcup.physics import c as c_physics

    c_physics.quiet_timers()

    full = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    init = np.zeros((len(d0.qpos), mujoco.mj_stateSize(m, full)))
    d = mujoco.MjData(m)
    for i in range(len(init)):
        d.qpos[:], d.qvel[:] = np.asarray(d0.qpos[i], np.float64), np.asarray(d0.qvel[i], np.float64)
        mujoco.mj_getState(m, d, init[i], full)
    return init, np.repeat(np.asarray(torque, np.float64), substeps, axis=1)


def learn_in_fresh_process(out: str, cache: str, flags: list[str]) -> tuple[float, str]:
    """``mjx-ballcup learn --out out *flags`` in a fresh Python process with JAX's compilation cache at ``cache``:
    (its wall-clock seconds, what it printed); a failed run raises RuntimeError with its error output."""
    import subprocess
    import sys

    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache)
    env.pop("MJX_BALLCUP_NO_CACHE", None)
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "mjx_ballcup", "learn", "--out", out, *flags], capture_output=True,
                         text=True, env=env)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"learn failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return wall, res.stdout


def write_result(out, name, res: dict, title: str, lines, detail: str = "") -> None:
    """``<out>/<name>.json`` (``res``, with its ``meta``, :func:`machine_meta`) and ``<out>/<name>.md``: a heading,
    ``title`` with the machine, ``detail`` and the commit of ``res["meta"]``, then ``lines``."""
    import json

    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, f"{name}.json"), "w") as f:
        json.dump(res, f, indent=1)
    meta = res["meta"]
    where = ", ".join(x for x in (meta.get("cpu_model", "?"), f"{meta.get('cpu_count')} cores", detail,
                                  f"commit {meta.get('git_commit', '?')}") if x)
    write_markdown(out, name, [f"# {title} ({where})", ""] + list(lines))


def write_markdown(out, name, lines) -> None:
    """``<out>/<name>.md`` from table lines, also printed."""
    with open(os.path.join(out, f"{name}.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


def time_compiled(jax, fn, inputs, repeats):
    """(compile s, best run s, output, XLA buffer bytes) of jit(fn) on inputs, ahead-of-time compiled."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*inputs).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*inputs))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*inputs))
        times.append(time.perf_counter() - t0)
    mem = None
    try:
        ma = compiled.memory_analysis()
        mem = int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
    except Exception:  # noqa: BLE001 - not every backend reports it
        pass
    return compile_s, min(times), out, mem
