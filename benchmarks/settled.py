"""How much stopping settled rollouts could save, read from the committed studies' stores (no rollouts are run).

A rollout's outcome and return are provably fixed once it has diverged (``mjx_ballcup.env.task_signals``: a
non-finite state, the ball inside a wall, a ball faster than 50 m/s, a commanded cup out of reach, or more than the
allowed share of saturated steps; any of them makes it diverged, and a diverged rollout's return is 0 and its success
False whatever follows). Nothing else fixes them early: a caught ball can still be knocked out until the last state
(the success is judged there), and every crossing of the rim until the end adds to the return. So the most that
stopping could save is the diverged rollouts' share of all rollouts (were each stopped at its first step). This
script counts them in the held-out evaluations of the final studies (10 or 20 learning seeds x 1000 test starts per
level) and writes ``<out>/settled.json`` and ``.md``:

  python benchmarks/settled.py --out benchmarks/results/settled
"""

from __future__ import annotations

import argparse
import json
import os
import sys

STUDIES = ("robust_final", "double_noise_final", "realistic_final")  # under results/


def count(folder: str) -> dict:
    """{(coupling, level): [diverged, rollouts]} over the store's held-out evaluation rows."""
    from mjx_ballcup import store

    out: dict = {}
    for row in store.Store.read(folder).rows(kind="eval"):
        if row.get("diverged") is None or not row.get("num"):
            continue
        c = out.setdefault((row["coupling"], float(row["level"])), [0, 0])
        c[0] += int(row["diverged"])
        c[1] += int(row["num"])
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--results", default=os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                                      "results"), help="the folder holding the studies")
    args = p.parse_args(argv)
    rows = []
    for study in STUDIES:
        for (coupling, level), (div, n) in sorted(count(os.path.join(args.results, study)).items()):
            if 1.0 <= level <= 5.0 or level == 8.0:
                rows.append(dict(study=study, coupling=coupling, level=level, diverged=div, rollouts=n,
                                 share=div / n))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "settled.json"), "w") as f:
        json.dump(dict(command="python benchmarks/settled.py --out " + args.out, rows=rows), f, indent=1)
    lines = ["# Diverged held-out rollouts: the most that stopping settled rollouts could save", "",
             "| study | coupling | level | diverged | rollouts | share |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['study']} | {r['coupling']} | {r['level']:g}x | {r['diverged']} | {r['rollouts']} | "
              f"{100 * r['share']:.3f} % |" for r in rows if r["coupling"] == "learned"]
    with open(os.path.join(args.out, "settled.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
