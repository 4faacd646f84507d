"""The main job cold and warm: two runs of the same ``mjx-ballcup learn`` in fresh processes, the first with an empty
JAX compilation cache, the second reading what the first wrote; per phase the compile seconds each printed, the
wall-clock, and whether the two runs' policies are byte-identical.

Writes ``<out>/warm_start.json`` and ``.md``. Example (the main job on its default configuration, C MuJoCo on the
CPU, about 3 min here):
  python benchmarks/warm_start.py --out benchmarks/results/warm_start
``--quick``: tiny sizes (a smoke test). Extra ``learn`` flags after ``--``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile

QUICK = ["--seeds", "1", "--phase-a.iterations", "2", "--phase-b.iterations", "2", "--phase-b.samples", "2",
         "--phase-b.conditions", "2", "--evaluation.num", "4", "--evaluation.noise-scales", "1"]


def one_run(out: str, cache: str, flags: list[str]) -> dict:
    from mjx_ballcup.bench import learn_in_fresh_process

    wall, printed = learn_in_fresh_process(out, cache, flags)
    compiles = [float(x) for x in re.findall(r"compiled in ([0-9.]+) s", printed)]
    return dict(wall_s=wall, compile_s=compiles, cache_entries=len(os.listdir(cache)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--quick", action="store_true", help="tiny sizes")
    p.add_argument("flags", nargs="*", help="more learn flags (after --)")
    args = p.parse_args(argv)
    flags = (QUICK if args.quick else []) + args.flags
    os.makedirs(args.out, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cache = os.path.join(tmp, "jax")
        runs = {name: one_run(os.path.join(tmp, name), cache, flags) for name in ("cold", "warm")}
        same = all(open(os.path.join(tmp, "cold", f), "rb").read() == open(os.path.join(tmp, "warm", f), "rb").read()
                   for f in ("phase_a/policy.npz", "phase_b/policy.npz"))
    import jax
    import mujoco

    from mjx_ballcup import bench
    from mjx_ballcup.physics import c as c_physics

    out = dict(meta=bench.machine_meta(jax, mujoco, args), command=["python", "benchmarks/warm_start.py"]
               + (argv if argv is not None else sys.argv[1:]), learn_flags=flags, engine=c_physics.engine(),
               runs=runs, policies_identical=same)
    with open(os.path.join(args.out, "warm_start.json"), "w") as f:
        json.dump(out, f, indent=1)
    lines = ["# The main job cold and warm", "", f"`mjx-ballcup learn {' '.join(flags)}` twice, fresh processes, one "
             f"JAX cache folder (empty before the first); C engine {out['engine']}; "
             f"{out['meta'].get('cpu_model', '')}.", "",
             "| run | compile s per program (phase a, phase b, ...) | wall s | cache entries after |",
             "|---|---|---|---|"]
    for name, r in runs.items():
        lines.append(f"| {name} | {', '.join(f'{c:.1f}' for c in r['compile_s'])} | {r['wall_s']:.1f} | "
                     f"{r['cache_entries']} |")
    lines += ["", f"Policies byte-identical between the two runs: {'yes' if same else 'NO'}.", ""]
    with open(os.path.join(args.out, "warm_start.md"), "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
