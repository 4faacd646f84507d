"""Make the teacher demonstration (see mjx_ballcup/demonstration.py for how, and why).

Cross-entropy search of a planar cup path with an idealised kinematic cup (the shipped file keeps the
best near miss, see mjx_ballcup.demonstration.search), then a 120 Hz "motion
capture" of cup and ball. Writes the .npz (by default the one shipped in the package), a markdown
note of how it was made and a figure.

  python experiments/make_demonstration.py --out mjx_ballcup/data/demonstration.npz
"""

import argparse
import json
import os
import sys

import mjx_ballcup  # noqa: F401  (XLA flags before jax)
from mjx_ballcup import demonstration as demo_lib
from mjx_ballcup import env as env_lib


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=os.path.join(os.path.dirname(demo_lib.__file__), "data", demo_lib.DATA_FILE))
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--population", type=int, default=400)
    p.add_argument("--elite", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.iterations < 1 or args.population < 2 or not 1 <= args.elite <= args.population:
        p.error("need iterations >= 1, population >= 2 and 1 <= elite <= population")
    env = env_lib.load()
    params, history = demo_lib.search(env, iterations=args.iterations, population=args.population,
                                      elite=args.elite, seed=args.seed)
    demo = demo_lib.record(env, params, seed=args.seed)
    demo.meta.update(search=dict(iterations=args.iterations, population=args.population, elite=args.elite,
                                 seed=args.seed, history=history))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    demo_lib.save(args.out, demo)
    note = os.path.splitext(args.out)[0] + ".md"
    with open(note, "w") as f:
        f.write(demo_lib.__doc__.strip() + "\n\n## This file\n\n```\n" + json.dumps(
            {k: v for k, v in demo.meta.items() if k != "search"}, indent=1) + "\n```\n\nMade with: `python "
            "experiments/make_demonstration.py " + " ".join(sys.argv[1:]) + "`; search history in the .npz meta.\n")
    plot(os.path.splitext(args.out)[0] + ".png", demo)
    print(f"wrote {args.out} ({len(demo.time)} samples at {demo.meta['rate_hz']} Hz), {note}; ball in cup: "
          f"{demo.meta['ball_in_cup']}, peak speed {demo.meta['peak_speed_m_s']:.2f} m/s, peak acceleration "
          f"{demo.meta['peak_acc_m_s2']:.1f} m/s^2")
    return 0


def plot(path, demo):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 4, figsize=(16, 3.6))
    ax[0].plot(demo.cup[:, 0], demo.cup[:, 2], label="cup")
    ax[0].plot(demo.ball[:, 0], demo.ball[:, 2], label="ball")
    ax[0].set(xlabel="x (m)", ylabel="z (m)", title="demonstration, x-z plane")
    ax[0].set_aspect("equal", adjustable="datalim")
    ax[0].legend()
    for k, n in enumerate("xyz"):
        ax[k + 1].plot(demo.time, demo.cup[:, k], label="cup")
        ax[k + 1].plot(demo.time, demo.ball[:, k], label="ball")
        ax[k + 1].set(xlabel="time (s)", ylabel=f"{n} (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
