"""The C MuJoCo physics backend against its limit and against MJX, side by side in one run.

Rows, each at batch B with the same perturbed starts (3x the paper's noise, seed 3) and horizon (2 s, 1000 physics
steps of 2 ms):
  open_loop   ``mujoco.rollout`` on all cores, replaying the torques of the c row: C MuJoCo alone, same work
  c           the closed loop (learned coupled DMP + OSC in JAX, C MuJoCo through the backend), one compiled program
  mjx         the same closed loop with MJX physics
  python      the plain loop a user would write: the same DMP, coupling and OSC in NumPy on C MuJoCo
              (mjx_ballcup.reference, float64, mj_step1 / mj_step2), one rollout per task on a pool of Python threads
              (``mj_step`` releases the GIL), --python-rollouts of the same starts
Each row: the best of ``--repeats`` warm runs after a first (compiling) one; the open loop and the c row take turns
over ``--rounds`` rounds and keep their best (this VM's speed drifts within minutes; the two are compared side by
side); threads and devices stated; the c row's engine (``mjx_ballcup.physics.c.engine``) in the header.

Writes ``<out>/c_backend.json`` and ``.md``. Example:
  python benchmarks/c_backend.py --out benchmarks/results/c_backend
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 256, 1024])
    p.add_argument("--horizon", type=int, default=200, help="control steps of 10 ms")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rounds", type=int, default=3, help="rounds in which the open loop and the c row take turns "
                   "(each keeps its best round; the mjx row runs in the first)")
    p.add_argument("--host-devices", type=int, default=2)
    p.add_argument("--skip-mjx", action="store_true", help="no MJX rows (they take most of the time)")
    p.add_argument("--python-rollouts", type=int, default=32, help="rollouts of the python row (0: none)")
    args = p.parse_args(argv)
    if min(args.batch_sizes + [args.horizon - 1, args.repeats, args.rounds, args.host_devices,
                               args.python_rollouts + 1]) < 1:
        p.error("batch sizes, repeats, rounds, host-devices must be >= 1 and horizon >= 2")
    return args


def main(argv=None):
    args = parse(argv)
    from mjx_ballcup import _xla

    if args.host_devices > 1:
        _xla.set_host_device_count(args.host_devices)
    from concurrent.futures import ThreadPoolExecutor

    import jax
    import mujoco
    import numpy as np
    from mujoco import rollout as mj_rollout

    from mjx_ballcup import build, osc, physics, policyfile, reference
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib
    from mjx_ballcup.bench import LEARNED_POLICY, best_of, machine_meta, open_loop_inputs, write_markdown
    from mjx_ballcup.physics import c as c_physics

    env = env_lib.load()
    m = env.mj_model
    meta = machine_meta(jax, mujoco, args)
    coupled, params, _ = policyfile.load_policy(LEARNED_POLICY)
    cfg = rollout_lib.RolloutConfig(horizon=args.horizon)
    sub = round(cfg.control_dt / env.timestep)
    threads = c_physics.default_threads()
    rows = []
    pool = mj_rollout.Rollout(nthread=threads)
    datas = [mujoco.MjData(m) for _ in range(threads)]
    for b in args.batch_sizes:
        keys = jax.random.split(jax.random.key(3), b)
        d0 = jax.vmap(lambda k: env_lib.reset(k, env, env_lib.noise(3.0)))(keys)
        steps = b * args.horizon * sub
        torque = jax.jit(lambda d: rollout_lib.map_batch(
            lambda x: build.policy_rollout(env, coupled, cfg, "c")(params, x)[0].torque, d))(d0)
        # open loop: C MuJoCo alone from the same starts with the torques the C closed loop applied (held for each
        # control step's substeps): the same trajectories, contacts and solver work, without the control law
        init, ctrl = open_loop_inputs(m, d0, torque, sub)
        timed = {}  # kind -> (first s, best s, success): open_loop and c take turns over --rounds, MJX runs once
        fns = {}
        for backend in ("c",) + (() if args.skip_mjx else ("mjx",)):
            shard = rollout_lib.sharding_for(b) if physics.shardable(backend) else None  # C: one JAX device
            dd = jax.device_put(d0, shard) if shard is not None else d0
            single = build.policy_rollout(env, coupled, cfg, backend)
            fn = jax.jit(lambda d, single=single, shard=shard: jax.vmap(lambda t: env_lib.signals(env, t))(
                rollout_lib.map_batch(lambda x: single(params, x)[0], d, sharding=shard)).success)
            fns[backend] = (fn, dd, shard)

        def measure(kind, init=init, ctrl=ctrl, fns=fns):
            if kind == "open_loop":
                first, best = best_of(lambda: pool.rollout(m, datas, init, ctrl), args.repeats)
                return first, best, None
            fn, dd, _ = fns[kind]
            out = {}
            first, best = best_of(lambda: out.update(s=jax.block_until_ready(fn(dd))), args.repeats)
            return first, best, float(np.mean(out["s"]))

        for r in range(args.rounds):
            for kind in ("open_loop", "c") + (("mjx",) if "mjx" in fns and r == 0 else ()):
                first, best, succ = measure(kind)
                old = timed.get(kind)
                timed[kind] = (old[0] if old else first, min(best, old[1]) if old else best, succ)
        for kind, (first, best, succ) in timed.items():
            shard = fns[kind][2] if kind in fns else None
            row = dict(kind=kind, batch=b, threads=threads if kind in ("open_loop", "c") else 0,
                       devices=0 if kind == "open_loop" else (shard.mesh.size if shard is not None else 1),
                       first_s=first, best_s=best, env_steps_per_s=steps / best)
            rows.append(row | ({} if succ is None else dict(success_rate=succ)))
        open_rate = next(r for r in rows if r["batch"] == b and r["kind"] == "open_loop")["env_steps_per_s"]
        for r in rows:
            if r["batch"] == b:
                r["vs_open_loop"] = r["env_steps_per_s"] / open_rate
                extra = f", success {100 * r['success_rate']:.1f} %" if "success_rate" in r else ""
                print(f"B={b:5d} {r['kind']:9s}: {r['env_steps_per_s']:9.0f} env-steps/s "
                      f"({r['vs_open_loop']:.2f}x open loop; first run {r['first_s']:.1f} s){extra}", flush=True)
    pool.close()
    if args.python_rollouts:
        keys = jax.random.split(jax.random.key(3), args.python_rollouts)
        d0 = jax.vmap(lambda k: env_lib.reset(k, env, env_lib.noise(3.0)))(keys)
        qpos, qvel = np.asarray(d0.qpos, np.float64), np.asarray(d0.qvel, np.float64)

        def one(i):
            prim = reference.CoupledPrimitiveNP(coupled, params)
            return reference.coupled_rollout(env, prim, qpos[i], qvel[i], args.horizon, sub, osc.OSCGains())

        with ThreadPoolExecutor(threads) as ex:
            first, best = best_of(lambda: list(ex.map(one, range(args.python_rollouts))), args.repeats)
        steps = args.python_rollouts * args.horizon * sub
        rows.append(dict(kind="python", batch=args.python_rollouts, threads=threads, devices=0, first_s=first,
                         best_s=best, env_steps_per_s=steps / best))
        ref = min((r for r in rows if r["kind"] == "open_loop"), key=lambda r: abs(r["batch"] - 256), default=None)
        rows[-1]["vs_open_loop"] = steps / best / ref["env_steps_per_s"] if ref else float("nan")
        print(f"python loop, {threads} threads, {args.python_rollouts} rollouts: {steps / best:.0f} env-steps/s",
              flush=True)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "c_backend.json"), "w") as f:
        json.dump(dict(meta=meta, rows=rows), f, indent=1)
    lines = [f"{meta.get('cpu_model', meta['machine'])}, {meta['cpu_count']} cores, jax {meta['jax']}, mujoco "
             f"{meta['mujoco']}; horizon {args.horizon} control steps x {sub} physics steps; the c row's engine: "
             f"{meta['c_engine']}; best of {args.repeats} warm runs (open loop and c: in each of {args.rounds} "
             "rounds, taking turns)", "",
             "| rows | B | threads | JAX devices | env-steps/s | vs open loop | first run s (compile) | success |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        succ = f"{100 * r['success_rate']:.1f} %" if "success_rate" in r else ""
        lines.append(f"| {r['kind']} | {r['batch']} | {r['threads'] or ''} | {r['devices'] or ''} | "
                     f"{r['env_steps_per_s']:.0f} | {r['vs_open_loop']:.2f} | {r['first_s']:.1f} | {succ} |")
    write_markdown(args.out, "c_backend", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
