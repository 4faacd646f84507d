"""Every benchmark, one after the other (never two at once: they share the cores), into one folder, each in the
place its committed results have under ``benchmarks/results`` (BENCHMARKS: name, script, sub-folder, arguments):

  rollouts_per_second   physics vs mujoco.rollout, closed loop vs the NumPy loop, horizon, XLA flags (MJX)
  power_iteration       one PoWER iteration against batch, compile time, memory (MJX)
  c_backend             the C MuJoCo backend's closed loop against its open-loop limit and against MJX
  c_iteration           one PoWER iteration on the C backend beside MJX (into c_backend/)
  c_breakdown           where the C closed loop's time goes beyond the physics
  main_job              the main job, cold and warm, against its physics floor
  optimisations         the MJX path, one change at a time against the package's settings
  osc_law               the operational-space law's linear algebra, before and after
  cstep                 the C step for any model (two models) against mujoco.rollout and MJX
  ffi_overlap           a native call beside independent JAX work in one program
  stepenv               the step-wise environment against the episodic rollout
  uncertainty           rollouts of a drawn (uncertain) model against the nominal one
  strategy_update       each policy-search method's update without the rollouts
  settled               the diverged held-out rollouts of the final studies (what stopping them could save)

Then writes <out>/summary.md: the end-to-end ratios of this run (the main job against its physics floor, evaluation
against training rollouts per second, the closed loop against the open loop per batch, one C iteration against its
physics, the main job's compile cold and warm) and the MJX headline numbers. Example:
  python benchmarks/run_all.py --out benchmarks/results            # nothing else on the cores while it runs
  python benchmarks/run_all.py --out runs/b --quick                 # tiny sizes (a smoke test)
  python benchmarks/run_all.py --out runs/b --only main_job c_backend c_iteration   # a part, and its summary rows
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
_TINY_LEARN = ["--seeds", "1", "--phase-a.iterations", "2", "--phase-b.iterations", "2", "--phase-b.samples", "2",
               "--phase-b.conditions", "2", "--evaluation.num", "4", "--evaluation.noise-scales", "1"]
# name -> (script, sub-folder of --out, its arguments, its arguments under --quick)
BENCHMARKS = {
    "rollouts_per_second": ("rollouts_per_second.py", "", [], [
        "--batch-sizes", "2", "--physics-batch-sizes", "2", "--horizon", "10", "--physics-horizon", "4", "--horizons",
        "10", "--horizon-batch", "2", "--repeats", "1", "--python-loop-rollouts", "2", "--defaults-batch", "0"]),
    "power_iteration": ("power_iteration.py", "", [], [
        "--samples", "1", "--conditions", "2", "--horizon", "10", "--iterations", "1"]),
    "c_backend": ("c_backend.py", "c_backend", [], ["--batch-sizes", "2", "--horizon", "10", "--repeats", "1"]),
    "c_iteration": ("power_iteration.py", "c_backend", [
        "--samples", "15", "--conditions", "16", "--backends", "c", "mjx", "--iterations", "3"], [
        "--samples", "1", "--conditions", "2", "--horizon", "10", "--iterations", "1", "--backends", "c"]),
    "c_breakdown": ("c_breakdown.py", "c_breakdown", [], [
        "--batch", "4", "--horizon", "3", "--repeats", "1", "--rounds", "1"]),
    "main_job": ("main_job.py", "main_job", [], ["--repeats", "1", "--", *_TINY_LEARN]),
    "optimisations": ("optimisations.py", "", [], [
        "--batch", "2", "--horizon", "10", "--repeats", "1", "--variants", "baseline", "--task-starts", "4"]),
    "osc_law": ("osc_law.py", "osc_law", [], ["--batch", "2", "--horizon", "10", "--repeats", "1", "--skip-mjx"]),
    "cstep": ("cstep.py", "cstep", [], [
        "--models", "ball_cup", "--batch-sizes", "4", "--steps", "20", "--mjx-steps", "2", "--rounds", "1",
        "--repeats", "1"]),
    "ffi_overlap": ("ffi_overlap.py", "ffi_overlap", [], [
        "--batch", "4", "--nstep", "2", "--threads", "1", "--repeats", "1"]),
    "stepenv": ("stepenv.py", "stepenv", [], ["--batch", "2", "--repeats", "1"]),
    "uncertainty": ("uncertainty.py", "uncertainty", [], ["--batch", "4", "--repeats", "1"]),
    "strategy_update": ("strategy_update.py", "strategy_update", [], [
        "--samples", "2", "--conditions", "2", "--horizon", "10", "--seeds", "2", "--calls", "2", "--repeats", "1"]),
    "settled": ("settled.py", "settled", [], []),  # counts in the committed stores: no rollouts, no quick sizes
}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--quick", action="store_true", help="tiny sizes: checks that everything runs")
    p.add_argument("--only", nargs="+", default=list(BENCHMARKS), choices=list(BENCHMARKS), metavar="NAME",
                   help="the benchmarks to run (default: all, in this order): " + ", ".join(BENCHMARKS))
    p.add_argument("--skip", nargs="*", default=[], choices=list(BENCHMARKS), metavar="NAME",
                   help="benchmarks not to run")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    times = {}
    for name, (script, sub, full, quick) in BENCHMARKS.items():
        if name not in args.only or name in args.skip:
            continue
        # the script's path relative to the working folder, as meta.json records it (no machine's absolute path)
        cmd = [sys.executable, os.path.relpath(os.path.join(HERE, script)), "--out", os.path.join(args.out, sub),
               *(quick if args.quick else full)]
        print(f"== {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True)
        times[name] = time.perf_counter() - t0
    write_summary(args.out, times)
    import mjx_ballcup
    from mjx_ballcup import provenance

    mjx_ballcup.setup_host_devices()  # the devices the benchmarks used (each asked for its own)
    provenance.write_meta(args.out, seconds=times, quick=args.quick)
    return 0


def _load(out, times, name):
    """The JSON that benchmark ``name`` wrote in this run (None if it did not run now: never an older file)."""
    if name not in times:
        return None
    script, sub, _, _ = BENCHMARKS[name]
    with open(os.path.join(out, sub, script.replace(".py", ".json"))) as f:
        return json.load(f)


def end_to_end(out, times) -> list[tuple[str, str, str]]:
    """The summary's end-to-end rows (quantity, measured, goal), each from benchmarks of this run only."""
    rows = []
    mj = _load(out, times, "main_job")
    if mj:
        whole = {r["run"]: r for r in mj["table"] if r["part"] == "whole job (process)"}
        comp = {r["run"]: r["wall_s"] for r in mj["table"] if r["part"] == "phases' compile"}
        rows.append(("the main job (a fresh process) against its physics floor, cold / warm",
                     " / ".join(f"**{whole[k]['ratio']:.2f}x** ({whole[k]['wall_s']:.1f} / {whole[k]['floor_s']:.1f} s)"
                                for k in ("cold", "warm")), "at most 1.25x"))
        parts, cold = mj["parts"], mj["runs"]["cold"]
        train = parts["phase_b"]["rollouts"] / cold["phase_b"]["wall_s"]
        ev = parts["evaluation"]["rollouts"] / cold["evaluation_s"]
        rows.append(("evaluation against phase (b) rollouts per second (the cold run)",
                     f"**{ev / train:.2f}x** ({ev:.0f} / {train:.0f} rollouts/s)", "1x"))
        rows.append(("the main job's programs' compile, cold / warm (persistent cache)",
                     f"{comp['cold']:.1f} s / {comp['warm']:.1f} s", "warm from the cache"))
    cb = _load(out, times, "c_backend")
    if cb:
        c = [r for r in cb["rows"] if r["kind"] == "c"]
        rows.append(("the C closed loop against the open loop replaying its torques, per batch",
                     ", ".join(f"B={r['batch']}: **{r['vs_open_loop']:.2f}x**" for r in c), "at least 0.95x at 256"))
    it = _load(out, times, "c_iteration")
    if cb and it:
        opened = [r for r in cb["rows"] if r["kind"] == "open_loop"]
        for r in (r for r in it["rows"] if r["backend"] == "c"):
            floor = min(opened, key=lambda x: abs(x["batch"] - r["batch"]))
            rows.append((f"one PoWER iteration on the C backend ({r['batch']} rollouts) against its physics alone "
                         f"(the open loop at B={floor['batch']})",
                         f"**{floor['env_steps_per_s'] / r['env_steps_per_s']:.2f}x** ({r['seconds_median']:.2f} s)",
                         "at most 1.1x"))
    return rows


def write_summary(out, times):
    lines = ["# Benchmark summary", "", "All ratios below come from one run of `python benchmarks/run_all.py` "
             "(numbers side by side in the same process or the same session).", ""]
    meta = next((d["meta"] for d in (_load(out, times, n) for n in times) if d and "meta" in d), None)
    if meta:
        lines += [f"Machine: {meta.get('cpu_model', meta.get('processor', meta['machine']))}, {meta['cpu_count']} "
                  f"cores, jax {meta['jax']}, mujoco {meta['mujoco']}, commit {meta.get('git_commit', '?')}.", ""]
    e2e = end_to_end(out, times)
    if e2e:
        lines += ["| quantity | measured | goal |", "|---|---|---|"] + [f"| {a} | {b} | {c} |" for a, b, c in e2e]
        lines.append("")
    r = _load(out, times, "rollouts_per_second")
    if r:
        rows = r["rows"]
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
    pw = _load(out, times, "power_iteration")
    if pw:
        at = min(pw["rows"], key=lambda x: abs(x["batch"] - 256))
        lines.append(
            f"- one PoWER iteration (MJX) of {at['batch']} rollouts of {at['horizon']} control steps: "
            f"{at['seconds_median']:.2f} s (target < 2.5 s for 256 two-second rollouts); compile "
            f"{at['compile_s']:.1f} s (target < 60 s)"
        )
    op = _load(out, times, "optimisations")
    if op:
        lines.append(f"- optimisations: {len(op['rows'])} variants, see optimisations.md and NOTES.md")
    lines += ["", "Wall time of each benchmark: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items())]
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
