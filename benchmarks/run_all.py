"""Every benchmark, one after the other (never two at once: they share the cores), into one folder.

  rollouts_per_second.py   physics vs mujoco.rollout, closed loop vs the NumPy loop, horizon, XLA flags
  power_iteration.py       one PoWER iteration against batch, compile time, memory
  c_backend.py             the C MuJoCo backend against its open-loop limit and against MJX
  optimisations.py         one change at a time against the package's settings
  osc_law.py               the operational-space law's linear algebra, before and after

Then writes <out>/summary.md with the headline ratios, all measured in this run. Example:
  python benchmarks/run_all.py --out benchmarks/results            # about 25 minutes on 2 cores
  python benchmarks/run_all.py --out runs/b --quick                 # tiny sizes (a smoke test)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))

QUICK = {
    "rollouts_per_second.py": [
        "--batch-sizes",
        "2",
        "--physics-batch-sizes",
        "2",
        "--horizon",
        "10",
        "--physics-horizon",
        "4",
        "--horizons",
        "10",
        "--horizon-batch",
        "2",
        "--repeats",
        "1",
        "--python-loop-rollouts",
        "2",
        "--defaults-batch",
        "0",
    ],
    "power_iteration.py": ["--samples", "1", "--conditions", "2", "--horizon", "10", "--iterations", "1"],
    "c_backend.py": ["--batch-sizes", "2", "--horizon", "10", "--repeats", "1"],
    "optimisations.py": [
        "--batch",
        "2",
        "--horizon",
        "10",
        "--repeats",
        "1",
        "--variants",
        "baseline",
        "--task-starts",
        "4",
    ],
    "osc_law.py": ["--batch", "2", "--horizon", "10", "--repeats", "1", "--skip-mjx"],
}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--quick", action="store_true", help="tiny sizes: checks that everything runs")
    p.add_argument("--skip", nargs="*", default=[], choices=list(QUICK), help="benchmarks not to run")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    times = {}
    for script in QUICK:
        if script in args.skip:
            continue
        cmd = [sys.executable, os.path.join(HERE, script), "--out", args.out] + (QUICK[script] if args.quick else [])
        print(f"== {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True)
        times[script] = time.perf_counter() - t0
    write_summary(args.out, times)
    import mjx_ballcup
    from mjx_ballcup import provenance

    mjx_ballcup.setup_host_devices()  # the devices the benchmarks used (each asked for its own)
    provenance.write_meta(args.out, seconds=times, quick=args.quick)
    return 0


def _load(out, name):
    path = os.path.join(out, name)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def write_summary(out, times):
    lines = [
        "# Benchmark summary",
        "",
        "All ratios below come from one run of `python benchmarks/run_all.py` "
        "(numbers side by side in the same process or the same session).",
        "",
    ]
    r = _load(out, "rollouts_per_second.json")
    if r:
        meta, rows = r["meta"], r["rows"]
        lines.append(
            f"Machine: {meta.get('cpu_model', meta['machine'])}, {meta['cpu_count']} cores, devices "
            f"{meta['devices']}, jax {meta['jax']}, mujoco {meta['mujoco']}."
        )
        lines.append("")
        py = next((x for x in rows if x["kind"] == "numpy_closed_loop"), None)
        mj = [x for x in rows if x["kind"] == "mjx_closed_loop"]
        if py and mj:
            at = min(mj, key=lambda x: abs(x["batch"] - 256))
            lines.append(
                f"- closed loop, MJX at batch {at['batch']}: {at['rollouts_per_s']:.1f} rollouts/s; NumPy/C "
                f"Python loop: {py['rollouts_per_s']:.2f} rollouts/s; ratio "
                f"{at['env_steps_per_s'] / py['env_steps_per_s']:.1f}x (target 20x)"
            )
        phys = {x["batch"]: x for x in rows if x["kind"] == "mjx_physics"}
        crol = {x["batch"]: x for x in rows if x["kind"] == "c_rollout"}
        pairs = [(b, phys[b]["env_steps_per_s"] / crol[b]["env_steps_per_s"]) for b in sorted(phys) if b in crol]
        if pairs:
            lines.append(
                "- physics only, MJX / mujoco.rollout (all cores) at each batch: "
                + ", ".join(f"B={b}: {q:.2f}x" for b, q in pairs)
                + " (goal 1x)"
            )
    pw = _load(out, "power_iteration.json")
    if pw:
        rows = pw["rows"]
        at = min(rows, key=lambda x: abs(x["batch"] - 256))
        lines.append(
            f"- one PoWER iteration of {at['batch']} rollouts of {at['horizon']} control steps: "
            f"{at['seconds_median']:.2f} s (target < 2.5 s for 256 two-second rollouts); compile "
            f"{at['compile_s']:.1f} s (target < 60 s)"
        )
    op = _load(out, "optimisations.json")
    if op:
        lines.append(f"- optimisations: {len(op['rows'])} variants, see optimisations.md and NOTES.md")
    lines += ["", "Wall time of each benchmark: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items())]
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
