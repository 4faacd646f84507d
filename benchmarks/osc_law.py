"""The operational-space law's linear algebra, before and after, side by side in one run.

``lapack``: the textbook form the package had first (``jax.scipy.linalg.cho_factor`` / ``cho_solve`` for M^-1 J^T,
``jnp.linalg.inv`` for Lambda); ``elementwise``: :func:`mjx_ballcup.osc.osc_torque` (small Cholesky factors and
substitutions written out, Lambda never formed). Rows at batch B, each the best of ``--repeats`` warm runs, the two laws
taking turns:
  law          the law alone, B states x the horizon's control steps in one ``lax.scan`` (ms per control step)
  closed_c     the closed loop (shipped learned coupling, 3x noise, 2 s by default) with the C backend
  closed_mjx   the same with MJX physics on the host devices
plus the largest torque difference between the two laws over those states and the success of each closed loop.

Writes ``<out>/osc_law.json`` and ``.md``. Example:
  python benchmarks/osc_law.py --out benchmarks/results/osc_law
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--horizon", type=int, default=200, help="control steps of 10 ms")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--host-devices", type=int, default=2)
    p.add_argument("--skip-mjx", action="store_true")
    args = p.parse_args(argv)
    if min(args.batch, args.repeats, args.host_devices, args.horizon - 1) < 1:
        p.error("batch, repeats and host-devices must be >= 1 and horizon >= 2")
    return args


def lapack_law(arm, kin, target, gains):
    """The first form of the law: LAPACK-backed factorisation, solve and inverse."""
    import jax
    import jax.numpy as jnp

    from mjx_ballcup import osc

    acc_lin = target.acc + gains.kp_pos * (target.pos - kin.pos) + gains.kd_pos * (target.vel - kin.vel)
    acc_rot = gains.kp_rot * osc.orientation_error(kin.rot, jnp.asarray(arm.home_rot)) - gains.kd_rot * kin.omega
    xdd = jnp.concatenate([acc_lin, acc_rot]) - kin.jdot_qdot
    minv_jt = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(kin.mass), kin.jac.T)
    lam = jnp.linalg.inv(kin.jac @ minv_jt + gains.reg * jnp.eye(6))
    jbar = minv_jt @ lam
    posture = kin.mass @ (gains.kp_null * (jnp.asarray(arm.home_q) - kin.q) - gains.kd_null * kin.qd)
    tau = kin.jac.T @ (lam @ xdd) + kin.bias + posture - kin.jac.T @ (jbar.T @ posture)
    return jnp.clip(tau, -jnp.asarray(arm.torque_limit), jnp.asarray(arm.torque_limit))


def best_interleaved(fns: dict, repeats: int) -> dict:
    """The best time of each warm function, the functions taking turns (drift of the machine hits both alike)."""
    for fn in fns.values():
        fn()
    best = {k: float("inf") for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


def main(argv=None):
    args = parse(argv)
    from mjx_ballcup import _xla

    _xla.set_host_device_count(args.host_devices)
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np

    from mjx_ballcup import build, osc, physics, policyfile
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib
    from mjx_ballcup.bench import LEARNED_POLICY, machine_meta, write_markdown

    env = env_lib.load()
    meta = machine_meta(jax, mujoco, args)
    coupled, params, _ = policyfile.load_policy(LEARNED_POLICY)
    cfg = rollout_lib.RolloutConfig(horizon=args.horizon)
    b = args.batch
    d0 = jax.vmap(lambda k: env_lib.reset(k, env, env_lib.noise(3.0)))(jax.random.split(jax.random.key(3), b))
    laws = {"lapack": lapack_law, "elementwise": osc.osc_torque}
    rows = []

    # the law alone on the C backend's kinematics at the start states, random targets and velocities
    phys = physics.make("c", env, cfg.control_dt)
    kin = jax.jit(jax.vmap(lambda d: phys.kinematics(phys.init(d))))(d0)
    r = jax.random.normal(jax.random.key(0), (4, b, 7))
    kin = kin._replace(qd=kin.qd + r[3])
    target = osc.CupTarget(pos=kin.pos + 0.05 * r[0, :, :3], vel=0.5 * r[1, :, :3], acc=5.0 * r[2, :, :3])
    arm = env_lib.make_task(env).arm
    taus, fns = {}, {}
    for name, law in laws.items():
        one = jax.vmap(lambda k, t, law=law: law(arm, k, t, osc.OSCGains()))
        scan = jax.jit(lambda k, t, one=one: jax.lax.scan(
            lambda c, _: ((jax.tree.map(lambda x: x * 1.0000001, c[0]), c[1]), jnp.sum(one(*c))), (k, t), None,
            length=cfg.horizon)[1])
        fns[name] = lambda scan=scan: jax.block_until_ready(scan(kin, target))
        taus[name] = np.asarray(jax.jit(one)(kin, target))
    for name, best in best_interleaved(fns, args.repeats).items():
        rows.append(dict(kind="law", law=name, batch=b, ms_per_control_step=1e3 * best / cfg.horizon))
    diff = float(np.max(np.abs(taus["lapack"] - taus["elementwise"])))
    scale = float(np.max(np.abs(taus["lapack"])))

    for backend in ("c",) + (() if args.skip_mjx else ("mjx",)):
        shard = rollout_lib.sharding_for(b) if physics.shardable(backend) else None
        dd = jax.device_put(d0, shard) if shard is not None else d0
        fns, outs = {}, {}
        for name, law in laws.items():
            osc.osc_torque = law  # the rollout engine calls osc.osc_torque when it is traced
            try:
                single = build.policy_rollout(env, coupled, cfg, backend)
                fn = jax.jit(lambda d, single=single, shard=shard: jax.vmap(lambda t: env_lib.signals(env, t))(
                    rollout_lib.map_batch(lambda x: single(params, x)[0], d, sharding=shard)).success)
                fn = fn.lower(dd).compile()
            finally:
                osc.osc_torque = laws["elementwise"]
            out = outs[name] = {}
            fns[name] = lambda fn=fn, out=out, dd=dd: out.update(s=jax.block_until_ready(fn(dd)))
        for name, best in best_interleaved(fns, args.repeats).items():
            out = outs[name]
            rows.append(dict(kind=f"closed_{backend}", law=name, batch=b, best_s=best,
                             env_steps_per_s=b * cfg.horizon * phys.substeps / best,
                             success_rate=float(np.mean(out["s"])),
                             devices=shard.mesh.size if shard is not None else 1))
    for r in rows:
        base = next(x for x in rows if x["kind"] == r["kind"] and x["law"] == "lapack")
        key = "ms_per_control_step" if r["kind"] == "law" else "best_s"
        r["speedup"] = base[key] / r[key]
        what = (f"{r['ms_per_control_step']:.3f} ms per control step" if r["kind"] == "law" else
                f"{r['env_steps_per_s']:.0f} env-steps/s, success {100 * r['success_rate']:.1f} %")
        print(f"{r['kind']:10s} {r['law']:11s}: {what} ({r['speedup']:.2f}x)", flush=True)
    print(f"largest torque difference between the laws: {diff:.2e} N m (largest torque {scale:.1f} N m)")
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "osc_law.json"), "w") as f:
        json.dump(dict(meta=meta, rows=rows, max_torque_difference=diff, max_torque=scale), f, indent=1)
    lines = [f"{meta.get('cpu_model', meta['machine'])}, {meta['cpu_count']} cores, jax {meta['jax']}; batch {b}, "
             f"best of {args.repeats} warm runs; largest torque difference between the laws {diff:.1e} N m "
             f"(largest torque {scale:.0f} N m)", "",
             "| row | law | JAX devices | ms per control step | env-steps/s | success | speed-up |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        ms = f"{r['ms_per_control_step']:.3f}" if "ms_per_control_step" in r else ""
        rate = f"{r['env_steps_per_s']:.0f}" if "env_steps_per_s" in r else ""
        succ = f"{100 * r['success_rate']:.1f} %" if "success_rate" in r else ""
        lines.append(f"| {r['kind']} | {r['law']} | {r.get('devices', '')} | {ms} | {rate} | {succ} | "
                     f"{r['speedup']:.2f}x |")
    write_markdown(args.out, "osc_law", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
