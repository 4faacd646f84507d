"""Does XLA's CPU runtime run a native FFI call (the C physics) at the same time as independent JAX work?

The probe behind hiding the closed loop's JAX side behind its physics: one compiled program holding a cstep call
(``mjx_ballcup.physics.cstep``, MJX's humanoid, B rows x ``nstep`` physics steps on ``threads`` native threads) and
an independent chain of batched matmuls (nothing flows between them), timed against each alone. Overlapped, the
program takes about the longer of the two; run one after the other, their sum.

Writes ``<out>/ffi_overlap.json`` and ``.md``. Example (under a minute):
  python benchmarks/ffi_overlap.py --out benchmarks/results/ffi_overlap
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--nstep", type=int, default=20)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import mujoco
    from cstep import models  # benchmarks/cstep.py: the humanoid MJX ships

    from mjx_ballcup.bench import best_of, machine_meta, write_result
    from mjx_ballcup.physics import cstep

    m = models(["humanoid"])["humanoid"]
    rows = []
    with jax.enable_x64(True):
        state = jnp.stack([cstep.get_state(m, mujoco.MjData(m))] * args.batch)
        ctrl = jnp.zeros((args.batch, m.nu))
        x = jnp.ones((args.batch, 64, 64), jnp.float32)

        def work(x):
            for _ in range(40):
                x = jnp.tanh(jnp.einsum("bij,bjk->bik", x, x) * 0.01)
            return x

        for threads in args.threads:
            step = cstep.make_step(m, nstep=args.nstep, threads=threads)
            fns = dict(physics=(jax.jit(lambda r, step=step: step(r, ctrl)), (state,)),
                       jax=(jax.jit(work), (x,)),
                       both=(jax.jit(lambda r, x, step=step: (step(r, ctrl), work(x))), (state, x)))
            t = {k: best_of(lambda f=f, a=a: jax.block_until_ready(f(*a)), args.repeats)[1] for k, (f, a) in
                 fns.items()}
            row = dict(threads=threads, physics_s=t["physics"], jax_s=t["jax"], both_s=t["both"],
                       sum_s=t["physics"] + t["jax"], max_s=max(t["physics"], t["jax"]))
            row["hidden"] = (row["sum_s"] - row["both_s"]) / min(t["physics"], t["jax"])  # 1: overlapped, 0: serial
            rows.append(row)
            print(f"threads {threads}: physics {1e3 * t['physics']:.1f} ms, jax {1e3 * t['jax']:.1f} ms, both "
                  f"{1e3 * t['both']:.1f} ms (sum {1e3 * row['sum_s']:.1f}, max {1e3 * row['max_s']:.1f}; hidden "
                  f"{100 * row['hidden']:.0f} % of the shorter)", flush=True)
    res = dict(meta=machine_meta(jax, mujoco, args), command=["python", "benchmarks/ffi_overlap.py"]
               + (argv if argv is not None else sys.argv[1:]), rows=rows)
    lines = [f"humanoid, B = {args.batch}, nstep = {args.nstep}; best of {args.repeats}", "",
             "| physics threads | physics ms | JAX ms | both in one program ms | sum | max | hidden |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['threads']} | {1e3 * r['physics_s']:.1f} | {1e3 * r['jax_s']:.1f} | {1e3 * r['both_s']:.1f} | "
              f"{1e3 * r['sum_s']:.1f} | {1e3 * r['max_s']:.1f} | {100 * r['hidden']:.0f} % |" for r in rows]
    write_result(args.out, "ffi_overlap", res, "A native FFI call beside independent JAX work in one program", lines)

if __name__ == "__main__":
    main()
