"""Reproducer: a jax.pure_callback inside lax.scan inside shard_map over two CPU devices deadlocks on jax 0.10.2 once a
callback moves about 100 KB per device (the reason mjx_ballcup.physics.shardable("c") is False).

Runs each case in a child process with a time limit and prints whether it finished. Measured on the 2-core AMD EPYC
(jax 0.10.2): 64 x 300 float32 per device finishes in 0.1 s, 128 x 300 hangs (every thread idle), one device with
1024 x 300 finishes; the same with and without the package's XLA flags.

  python benchmarks/callback_shard_map_hang.py
"""

from __future__ import annotations

import argparse
import subprocess
import sys

CHILD = r"""
import os, sys
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
import jax, jax.numpy as jnp, numpy as np
devices, per_device, width = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])

def one(x):
    def body(c, _):
        c = jax.pure_callback(lambda a: (np.asarray(a) * 1.0001).astype(np.float32),
                              jax.ShapeDtypeStruct(c.shape, c.dtype), c, vmap_method="broadcast_all")
        return jnp.sin(c) + 0.1, None
    return jax.lax.scan(body, x, None, length=10)[0]

mesh = jax.sharding.Mesh(np.array(jax.devices()[:devices]), ("b",))
spec = jax.sharding.PartitionSpec("b")
x = jax.device_put(jnp.ones((devices * per_device, width)), jax.sharding.NamedSharding(mesh, spec))
f = jax.jit(jax.shard_map(jax.vmap(one), mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))
f(x).block_until_ready()
print("finished")
"""


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--timeout", type=float, default=30.0, help="seconds before a case counts as hung")
    args = p.parse_args(argv)
    import jax

    print(f"jax {jax.__version__}")
    for devices, per_device, width in [(2, 64, 300), (2, 128, 300), (1, 1024, 300)]:
        try:
            out = subprocess.run([sys.executable, "-c", CHILD, str(devices), str(per_device), str(width)],
                                 capture_output=True, text=True, timeout=args.timeout)
            result = "finished" if "finished" in out.stdout else f"failed: {out.stderr.strip()[-200:]}"
        except subprocess.TimeoutExpired:
            result = f"hung (> {args.timeout:g} s)"
        print(f"{devices} device(s), {per_device} x {width} float32 per device "
              f"({per_device * width * 4 / 1024:.0f} KB per callback): {result}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
