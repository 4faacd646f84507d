"""Where the C backend's closed loop spends its time, measured side by side in one run at one batch size.

Rows, each the same B perturbed starts (3x the paper's noise, seed 3), 2 s (200 control steps of 5 x 2 ms), the
shipped learned coupling:
  open_loop     ``mujoco.rollout`` on all cores replaying the closed loop's torques: C MuJoCo alone, same work
  host_calls    the backend's host side alone, from Python: one ``mujoco.batch`` call per control step (the
                substeps, then the position and velocity stages at the new state for the law) and the state and
                outputs copied out, the same torques; no JAX
  closed_loop   the compiled closed loop (JAX policy + OSC, C physics), the backend's default engine: the native
                FFI step (mjx_ballcup.physics.c_ffi; no Python per control step)
  closed_loop_python  the same with the Python engine (``mujoco.batch`` through ``jax.pure_callback``)
  cached        the Python engine's program with its host side answering every control step from a cache (no
                physics): the JAX side and the callback's round trip alone (the law runs on one state, so its
                arithmetic is the closed loop's)
  open_loop_timed, closed_loop_timed   open_loop and closed_loop with the wall-clock timer callback the mujoco
                wheel installs on import put back (mjcb_time; the package switches it off with the C physics,
                mjx_ballcup.physics.c.quiet_timers): what MuJoCo's timers cost (the same torques, checked)
Each row: the best of --repeats warm runs after a first one, in each of --rounds rounds that take the rows in turn
(this VM's speed drifts by up to 1.4x within minutes: a row's number is its best round's, and every row had the
same rounds). What the Python engine's closed loop adds to the open loop splits into host_calls - open_loop (the
batch API's per-step synchronisation and copies) and closed_loop_python - host_calls (the JAX side, the callback,
and their interplay with the physics threads); cached bounds the JAX side plus callback.

Writes ``<out>/c_breakdown.json`` and ``.md``. Example:
  python benchmarks/c_breakdown.py --out benchmarks/results/c_breakdown
"""

from __future__ import annotations

import argparse
import json
import os


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--horizon", type=int, default=200, help="control steps of 10 ms")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rounds", type=int, default=3, help="rounds over all rows (each row's best round is kept)")
    args = p.parse_args(argv)
    if min(args.batch, args.horizon - 1, args.repeats, args.rounds) < 1:
        p.error("batch, repeats and rounds must be >= 1 and horizon >= 2")
    return args


def main(argv=None):
    args = parse(argv)
    import jax
    import mujoco
    import numpy as np
    from mujoco import rollout as mj_rollout

    from mjx_ballcup import coupling, policyfile
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib
    from mjx_ballcup.bench import LEARNED_POLICY, best_of, machine_meta, open_loop_inputs, write_markdown
    from mjx_ballcup.physics import c as c_physics

    env = env_lib.load()
    m, b, h = env.mj_model, args.batch, args.horizon
    meta = machine_meta(jax, mujoco, args)
    coupled, params, _ = policyfile.load_policy(LEARNED_POLICY)
    cfg = rollout_lib.RolloutConfig(horizon=h)
    sub = round(cfg.control_dt / env.timestep)
    threads = c_physics.default_threads()
    d0 = jax.vmap(lambda k: env_lib.reset(k, env, env_lib.noise(3.0)))(jax.random.split(jax.random.key(3), b))
    policy = coupling.make_policy(coupled, env_lib.external_variable)
    engine = c_physics.engine()
    fns = {}
    for row, name in (("closed_loop", engine), ("closed_loop_python", "python")):
        ro = env_lib.make_rollout(env, policy, cfg, backend="c", c_engine=name)
        fns[row] = jax.jit(lambda d, ro=ro: rollout_lib.map_batch(lambda x: ro(params, x)[0].torque, d))
    torque = np.asarray(fns["closed_loop"](d0))
    if not np.array_equal(torque, np.asarray(fns["closed_loop_python"](d0))):
        raise AssertionError("the two engines' closed loops differ")

    init, ctrl = open_loop_inputs(m, d0, torque, sub)
    pool = mj_rollout.Rollout(nthread=threads)
    datas = [mujoco.MjData(m) for _ in range(threads)]
    host = c_physics.host_for(m, env.cup_site, sub, threads)  # the Python engine's own host side
    start = (np.asarray(d0.time, np.float64), np.asarray(d0.qpos, np.float64), np.asarray(d0.qvel, np.float64),
             np.asarray(d0.qacc_warmstart, np.float64))
    tau = np.asarray(torque, np.float64)

    def host_loop():
        rows, _ = host.run(None, None, start)
        for k in range(h):
            rows, _ = host.run(rows, tau[:, k])

    answers = {}
    real = host.run

    def cached(state, tau_, start_=None):  # the first answer of each kind, copied as the real call copies
        kind = start_ is not None
        if kind not in answers:
            answers[kind] = real(state, tau_, start_)
        rows, outs = answers[kind]
        return rows.copy(), [o.copy() for o in outs]

    def cached_loop():
        host.run = cached
        try:
            jax.block_until_ready(fns["closed_loop_python"](d0))
        finally:
            del host.run

    def timed(fn):  # fn with MuJoCo's timers as the wheel has them
        def run():
            c_physics.restore_timers()
            try:
                return fn()
            finally:
                c_physics.quiet_timers()
        return run

    if not np.array_equal(torque, np.asarray(timed(lambda: fns["closed_loop"](d0))())):
        raise AssertionError("MuJoCo's timers changed the closed loop")
    work = dict(open_loop=lambda: pool.rollout(m, datas, init, ctrl), host_calls=host_loop,
                closed_loop=lambda: jax.block_until_ready(fns["closed_loop"](d0)),
                closed_loop_python=lambda: jax.block_until_ready(fns["closed_loop_python"](d0)), cached=cached_loop,
                open_loop_timed=timed(lambda: pool.rollout(m, datas, init, ctrl)),
                closed_loop_timed=timed(lambda: jax.block_until_ready(fns["closed_loop"](d0))))
    t = {k: float("inf") for k in work}
    for r in range(args.rounds):
        for k, fn in work.items():
            t[k] = min(t[k], best_of(fn, args.repeats)[1])
        print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{k} {v:.3f} s" for k, v in t.items()), flush=True)
    pool.close()

    steps = b * h * sub
    rows = [dict(kind=k, batch=b, threads=threads, best_s=t[k], env_steps_per_s=steps / t[k],
                 ms_per_control_step=1000 * t[k] / h, vs_open_loop=t["open_loop"] / t[k])
            for k in work]
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "c_breakdown.json"), "w") as f:
        json.dump(dict(meta=meta | dict(engine=engine), rows=rows), f, indent=1)
    lines = [f"{meta.get('cpu_model', meta['machine'])}, {meta['cpu_count']} cores, {threads} physics threads, one JAX "
             f"device, jax {meta['jax']}, mujoco {meta['mujoco']}; B = {b}, {h} control steps x {sub} physics steps; "
             f"closed_loop's engine: {engine}; each row its best of {args.repeats} warm runs in each of {args.rounds} "
             "rounds", "",
             "| row | s | env-steps/s | ms per control step | vs open loop |", "|---|---|---|---|---|"]
    lines += [f"| {r['kind']} | {r['best_s']:.3f} | {r['env_steps_per_s']:.0f} | {r['ms_per_control_step']:.2f} | "
              f"{r['vs_open_loop']:.2f} |" for r in rows]
    write_markdown(args.out, "c_breakdown", lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
