"""results/ci/times.json from a .ci/run: per test set its wall-clock seconds (compilation included) and its pytest
counts, with the machine and the commit. Usage: times.py FAST_S LONG_S FAST_LOG LONG_LOG OUT."""

import json
import os
import platform
import re
import subprocess
import sys
import time


def counts(log: str) -> dict:
    """The counts of pytest's last summary line ('283 passed, 39 deselected in 249.01s')."""
    with open(log) as f:
        lines = [x for x in f.read().splitlines() if re.search(r"\d+ (passed|failed)", x)]
    if not lines:
        raise SystemExit(f"{log}: no pytest summary line")
    return {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|skipped|deselected|errors?)", lines[-1])}


def main(fast_s, long_s, fast_log, long_log, out):
    cpu = next((x.split(":", 1)[1].strip() for x in open("/proc/cpuinfo") if x.startswith("model name")), "?") \
        if os.path.exists("/proc/cpuinfo") else platform.processor()
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    rec = dict(date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), commit=commit,
               machine=dict(cpu=cpu, cores=os.cpu_count(), memory_gib=round(mem, 1), python=platform.python_version()),
               fast=dict(command="python -m pytest -x -n 2 --dist loadgroup tests", seconds=int(fast_s),
                         **counts(fast_log)),
               long=dict(command="python -m pytest -x -n 2 --dist loadgroup -m slow tests", seconds=int(long_s),
                         **counts(long_log)))
    with open(out, "w") as f:
        json.dump(rec, f, indent=1)
        f.write("\n")
    print(f"wrote {out}: fast {rec['fast']['passed']} passed in {fast_s} s, long {rec['long']['passed']} in {long_s} s")


if __name__ == "__main__":
    main(*sys.argv[1:])
