"""Markdown table from a rollouts_per_second.json (analysis kept apart from measurement).

  python benchmarks/make_table.py benchmarks/results/rollouts_per_second.json > benchmarks/results/rollouts_per_second.md
"""

import argparse
import contextlib
import io
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("json", help="a rollouts_per_second.json")
    args = p.parse_args(argv)
    try:
        with open(args.json) as f:
            data = json.load(f)
        meta, rows = data["meta"], data["rows"]
    except (OSError, ValueError, KeyError) as exc:
        p.error(f"{args.json} is not a benchmark result: {exc}")
    from rollouts_per_second import print_table

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        print_table(meta, rows)
    sys.stdout.write(buf.getvalue().lstrip("\n"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
