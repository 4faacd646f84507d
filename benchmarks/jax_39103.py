"""Reproducer: a jitted vmap of a matrix-vector product followed by a reduction, miscomputed on the CPU at large batch
(jax issue 39103), and the rollout engine's guard, a lax.map over vmapped chunks (mjx_ballcup.rollout.map_batch).

Each dtype runs in a child process (float64 needs jax_enable_x64 set before any work). Rows i = (i, 0, 0) through the
identity: the exact answer is i^2, and the largest relative error is printed per batch size. Needs jax and numpy only;
mjx_ballcup is imported for the guard where it is installed. Measured on the 2-core AMD EPYC, one virtual environment
per version (`pip install jax==V jaxlib==V numpy`): jax 0.10.0 and 0.10.1 compute every size correctly (6e-8 in
float32, 0 in float64); jax 0.10.2 errs by 2e-3 at 32769 rows in float32 (correct at 32768 and 65537) and at 16385
and 32769 in float64 (correct at 16384), with and without the package's XLA flags; map_batch with 256-row chunks is
correct at every size and version.

  python benchmarks/jax_39103.py
"""

from __future__ import annotations

import argparse
import subprocess
import sys

CHILD = r"""
import sys
import jax
dtype, sizes = sys.argv[1], [int(a) for a in sys.argv[2:]]
if dtype == "float64":
    jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
try:
    from mjx_ballcup.rollout import map_batch
except ImportError:
    map_batch = None
cells = []
for n in sizes:
    i = jnp.arange(n, dtype=dtype)
    x = jnp.stack((i, jnp.zeros_like(i), jnp.zeros_like(i)), axis=1)
    m = jnp.eye(3, dtype=dtype)
    single = lambda row: jnp.sum((m @ row) ** 2)
    ref = np.arange(n, dtype=np.float64) ** 2
    err = lambda y: float(np.max(np.abs(np.asarray(y, np.float64) - ref) / np.maximum(ref, 1)))
    cell = f"{n}: vmap {err(jax.jit(jax.vmap(single))(x)):.1e}"
    if map_batch is not None:
        cell += f", map_batch {err(jax.jit(lambda x: map_batch(single, x, chunk_size=256))(x)):.1e}"
    cells.append(cell)
print(f"jax {jax.__version__} {dtype}: " + "; ".join(cells))
"""

SIZES = {"float32": [32768, 32769, 65537], "float64": [16384, 16385, 32769]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dtypes", nargs="+", choices=sorted(SIZES), default=sorted(SIZES))
    args = p.parse_args(argv)
    for dtype in args.dtypes:
        out = subprocess.run([sys.executable, "-c", CHILD, dtype, *map(str, SIZES[dtype])], capture_output=True,
                             text=True, timeout=600)
        print(out.stdout.strip() if out.returncode == 0 else f"{dtype}: failed: {out.stderr.strip()[-300:]}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
