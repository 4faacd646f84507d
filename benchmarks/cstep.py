"""``mjx_ballcup.physics.cstep`` (C MuJoCo inside ``jax.jit``, any model) against ``mujoco.rollout`` and MJX on the CPU.

Per model and batch size: B open-loop rollouts of T physics steps from the same starts with the same random
controls (one row per step), stepped three ways: ``mujoco.rollout`` on all cores (the floor: C MuJoCo with no JAX),
``cstep.make_step(m)`` inside ``jax.jit(lax.scan(...))`` on the same cores (one FFI call per step for the whole
batch; and ``nstep=10`` with each control held 10 steps, rollout given the same held controls), and MJX
(``jit(vmap(scan(mjx.step)))``, float32, fewer steps: it is slower). The C rows alternate over ``--rounds``
(best of each); the final states of cstep and rollout are compared bit for bit.

Writes ``<out>/cstep.json`` and ``.md``. Example (about 3 min here):
  python benchmarks/cstep.py --out benchmarks/results/cstep
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def models(names):
    import glob

    import mujoco
    import mujoco.mjx

    from mjx_ballcup import env as env_lib

    out = {}
    for name in names:
        if name == "ball_cup":
            out[name] = env_lib.load().mj_model
        elif name == "humanoid":
            path = glob.glob(os.path.join(os.path.dirname(mujoco.mjx.__file__), "test_data", "humanoid",
                                          "humanoid.xml"))
            if not path:
                raise SystemExit("mujoco-mjx ships no test_data/humanoid/humanoid.xml here")
            out[name] = mujoco.MjModel.from_xml_path(path[0])
        else:
            raise SystemExit(f"unknown model {name!r}: ball_cup, humanoid")
    return out


def measure(name, m, b, args, pool, threads):
    """The rows (steps/s per kind) and checks (cstep's final states against rollout's) of one model and batch."""
    import jax
    import mujoco
    import numpy as np
    from mujoco import mjx

    from mjx_ballcup.bench import best_of
    from mjx_ballcup.physics import cstep

    full = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
    datas = [mujoco.MjData(m) for _ in range(threads)]
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    lo, hi = np.where(m.actuator_ctrllimited, lo, -1.0), np.where(m.actuator_ctrllimited, hi, 1.0)
    rng = np.random.default_rng(b)
    d = mujoco.MjData(m)
    starts, inits = [], []
    for _ in range(b):
        mujoco.mj_resetData(m, d)
        d.qvel[:] = rng.normal(0.0, 0.1, m.nv)
        starts.append(cstep.get_state(m, d))
        inits.append(np.empty(mujoco.mj_stateSize(m, full)))
        mujoco.mj_getState(m, d, inits[-1], full)
    starts, inits = np.stack(starts), np.stack(inits)
    mid, half = (lo + hi) / 2, 0.2 * (hi - lo) / 2  # a fifth of each control's range about its middle
    ctrl = rng.uniform(mid - half, mid + half, (b, args.steps, m.nu))
    held = np.repeat(ctrl[:, ::10], 10, axis=1)[:, :args.steps]
    timed, out, runs = {}, {}, {}
    runs["rollout"] = lambda: out.update(rollout=pool.rollout(m, datas, inits, ctrl)[0])
    runs["rollout_held"] = lambda: out.update(rollout_held=pool.rollout(m, datas, inits, held)[0])
    with jax.enable_x64(True):
        for nstep in (1, 10):
            step = cstep.make_step(m, nstep=nstep)
            us = (ctrl if nstep == 1 else held[:, ::10]).swapaxes(0, 1).copy()
            fn = jax.jit(lambda r, u, step=step: jax.lax.scan(lambda s, x: (step(s, x), None), r, u)[0])
            runs[f"cstep_nstep{nstep}"] = lambda fn=fn, us=us, k=f"cstep_nstep{nstep}": out.update(
                {k: np.asarray(jax.block_until_ready(fn(starts, us)))})
        for _ in range(args.rounds):  # the C kinds take turns, best of each
            for kind, run in runs.items():
                res = best_of(run, args.repeats)
                timed[kind] = min(timed.get(kind, (0.0, np.inf)), res, key=lambda t: t[1])
    lead = 1 + m.nq + m.nv  # time, qpos, qvel lead both kinds of row
    checks = [dict(model=name, batch=b, kind=kind, against=ref,
                   final_state_identical=bool(np.array_equal(out[kind][:, :lead], out[ref][:, -1, :lead])))
              for kind, ref in (("cstep_nstep1", "rollout"), ("cstep_nstep10", "rollout_held"))]
    if args.mjx_steps:
        mx = mjx.put_model(m)
        dx = jax.vmap(lambda q, v: mjx.make_data(mx).replace(qpos=q, qvel=v))(
            np.asarray(starts[:, 1:1 + m.nq], np.float32), np.asarray(starts[:, 1 + m.nq:lead], np.float32))
        us = np.asarray(ctrl[:, :args.mjx_steps], np.float32)
        fn = jax.jit(jax.vmap(lambda d, u: jax.lax.scan(
            lambda s, x: (mjx.step(mx, s.replace(ctrl=x)), None), d, u)[0].qpos))
        timed["mjx"] = best_of(lambda: jax.block_until_ready(fn(dx, us)), args.repeats)
    rows = []
    for kind, (first, best) in timed.items():
        per = args.mjx_steps if kind == "mjx" else args.steps
        rows.append(dict(model=name, kind=kind, batch=b, threads=threads if kind != "mjx" else 0,
                         steps_per_rollout=per, first_s=first, best_s=best, steps_per_s=b * per / best))
    base = {r["kind"]: r["steps_per_s"] for r in rows}
    for r in rows:
        r["vs_rollout"] = r["steps_per_s"] / base["rollout_held" if r["kind"] == "cstep_nstep10" else "rollout"]
        print(f"{name:9s} B={b:4d} {r['kind']:14s} {r['steps_per_s']:10.0f} steps/s ({r['vs_rollout']:.2f}x "
              "rollout)", flush=True)
    return rows, checks


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--models", nargs="+", default=["ball_cup", "humanoid"])
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 256])
    p.add_argument("--steps", type=int, default=1000, help="physics steps per rollout (C)")
    p.add_argument("--mjx-steps", type=int, default=100, help="physics steps per rollout (MJX); 0: no MJX")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args(argv)

    import jax
    import mujoco
    from mujoco import rollout as mj_rollout

    from mjx_ballcup.bench import machine_meta, write_markdown
    from mjx_ballcup.physics import c as c_physics

    threads = c_physics.default_threads()
    pool = mj_rollout.Rollout(nthread=threads)
    rows, checks = [], []
    for name, m in models(args.models).items():
        for b in args.batch_sizes:
            r, c = measure(name, m, b, args, pool, threads)
            rows, checks = rows + r, checks + c
    pool.close()
    os.makedirs(args.out, exist_ok=True)
    res = dict(meta=machine_meta(jax, mujoco, args), command=["python", "benchmarks/cstep.py"]
               + (argv if argv is not None else sys.argv[1:]), rows=rows, checks=checks)
    with open(os.path.join(args.out, "cstep.json"), "w") as f:
        json.dump(res, f, indent=1)
    lines = [f"# cstep against mujoco.rollout and MJX ({res['meta'].get('cpu_model', '?')}, {threads} threads, "
             f"commit {res['meta'].get('git_commit', '?')})", "",
             "| model | B | kind | steps per rollout | steps/s | vs rollout |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['model']} | {r['batch']} | {r['kind']} | {r['steps_per_rollout']} | {r['steps_per_s']:.0f} | "
              f"{r['vs_rollout']:.2f}x |" for r in rows]
    lines += ["", "Final states (time, qpos, qvel) of cstep against mujoco.rollout's: "
              + ", ".join(f"{c['model']} B={c['batch']} {c['kind']}: "
                          f"{'identical' if c['final_state_identical'] else 'DIFFERENT'}" for c in checks)]
    write_markdown(args.out, "cstep", lines)


if __name__ == "__main__":
    main()
