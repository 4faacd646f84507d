"""Make the teacher demonstration (see mjx_ballcup/demonstration.py for how, and why).

Cross-entropy search of a planar cup path with an idealised kinematic cup (the shipped file keeps the
best near miss, see mjx_ballcup.demonstration.search), then a 120 Hz "motion capture" of cup and ball.
Writes the .npz (by default the one shipped in the package), a markdown note of how it was made and a
figure. The shipped file was made with the defaults:

  python experiments/make_demonstration.py
"""

import argparse
import os
import sys

import mjx_ballcup  # noqa: F401  (XLA flags before jax)
from mjx_ballcup import demonstration as demo_lib


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=os.path.join(os.path.dirname(demo_lib.__file__), "data", demo_lib.DATA_FILE))
    p.add_argument("--iterations", type=int, default=15)
    p.add_argument("--population", type=int, default=400)
    p.add_argument("--elite", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--select", choices=["near_miss", "best"], default="near_miss")
    p.add_argument("--miss-range", type=float, nargs=2, default=[0.06, 0.10], metavar=("MIN", "MAX"),
                   help="for near_miss: how far (m) from the cup's centre the ball comes down")
    args = p.parse_args(argv)
    if args.iterations < 1 or args.population < 2 or not 1 <= args.elite <= args.population:
        p.error("need iterations >= 1, population >= 2 and 1 <= elite <= population")
    demo = demo_lib.make(args.out, iterations=args.iterations, population=args.population, elite=args.elite,
                         seed=args.seed, select=args.select, miss_range=tuple(args.miss_range),
                         command="python experiments/make_demonstration.py " + " ".join(sys.argv[1:]))
    print(f"wrote {args.out} ({len(demo.time)} samples at {demo.meta['rate_hz']} Hz); ball in cup with the "
          f"kinematic cup: {demo.meta['ball_in_cup']}, peak speed {demo.meta['peak_speed_m_s']:.2f} m/s, peak "
          f"acceleration {demo.meta['peak_acc_m_s2']:.1f} m/s^2")
    return 0


if __name__ == "__main__":
    sys.exit(main())
