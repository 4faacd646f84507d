"""Render a saved policy catching the ball under a perturbed start: an animated GIF and an image strip.

The rollout runs on --physics (default auto: C MuJoCo on the CPU; the same closed loop as training, qpos recorded
each control step); its states are replayed through C MuJoCo's offscreen renderer (EGL or OSMesa, whichever this
machine has: probed in a subprocess before mujoco is imported here). Where neither works the script says so and
exits 0 with a ``skipped.txt`` in the run folder, so a machine without OpenGL still runs everything else.

Writes into --out: <name>.gif, <name>_strip.png, <name>.json (start, outcome, backend).
  python experiments/render_video.py --policy reproduce_b_best --out results/reproduce
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from mjx_ballcup.physics import CHOICES as PHYSICS  # noqa: E402  (no jax: a light module)
from mjx_ballcup.physics import DEFAULT as PHYSICS_DEFAULT


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True,
                   help="a policy.npz written by learn or reproduce, or a shipped policy's name")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--name", default="catch")
    p.add_argument("--coupling", choices=["none", "hand", "learned"], default="learned")
    p.add_argument("--noise-scale", type=float, default=1.0, help="multiple of the training stds")
    p.add_argument("--seed", type=int, default=None, help="held-out seed of the perturbed starts (default: the "
                   "test seed, mjx_ballcup.seeds)")
    p.add_argument("--start-index", type=int, default=0, help="which of the seed's starts")
    p.add_argument("--horizon", type=int, default=200)
    p.add_argument("--every", type=int, default=2, help="render every k-th control step (100 Hz / k fps)")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--backend", choices=["auto", "egl", "osmesa"], default="auto", help="the OpenGL platform")
    p.add_argument("--physics", choices=PHYSICS, default=PHYSICS_DEFAULT, help="the rollout's physics")
    args = p.parse_args(argv)
    if args.noise_scale < 0 or args.start_index < 0 or min(args.horizon, args.every, args.width, args.height) < 1:
        p.error("noise-scale and start-index must be >= 0; horizon, every, width, height >= 1")
    return args


def main(argv=None) -> int:
    args = parse(argv)
    os.makedirs(args.out, exist_ok=True)
    from mjx_ballcup import render  # no mujoco import yet

    backend = render.find_backend(None if args.backend == "auto" else [args.backend])
    if backend is None:
        tried = (
            [args.backend]
            if args.backend != "auto"
            else (
                ([os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else [])
                + (os.environ.get("MJX_BALLCUP_GL_BACKENDS", "").split() or list(render.BACKENDS))
            )
        )
        msg = (
            f"no OpenGL platform for offscreen rendering (tried MUJOCO_GL={', '.join(tried)}); install EGL or "
            "OSMesa (e.g. libegl1 / libosmesa6) to get the video. Skipped."
        )
        print(msg)
        with open(os.path.join(args.out, f"{args.name}_skipped.txt"), "w") as f:
            f.write(msg + "\n")
        return 0
    os.environ["MUJOCO_GL"] = backend
    import jax
    import numpy as np

    from mjx_ballcup import build, coupling, physics, policyfile
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import rollout as rollout_lib

    try:
        args.policy = policyfile.resolve(args.policy)
        coupled, params, _ = policyfile.load_policy(args.policy)
    except policyfile.PolicyFileError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    env = env_lib.load()
    weights = build.coupling_variant(coupled, params.primitive, params.weights, args.coupling)
    params = coupling.PolicyParams(weights, params.primitive)
    if args.seed is None:
        from mjx_ballcup import seeds

        args.seed = seeds.TEST_SEED
    key = jax.random.split(jax.random.key(args.seed), args.start_index + 1)[args.start_index]
    data0 = env_lib.reset(key, env, env_lib.noise(args.noise_scale))
    rcfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt, horizon=args.horizon)
    traj, _ = build.single_rollout(env, coupled, rcfg, physics.resolve(args.physics))(params, data0)
    sig = env_lib.signals(env, traj)
    qpos = np.asarray(traj.qpos)[:: args.every]
    frames = render.render_qpos(env.mj_model, qpos, width=args.width, height=args.height)
    fps = 1.0 / (coupled.control_dt * args.every)
    render.write_gif(frames, os.path.join(args.out, f"{args.name}.gif"), fps)
    times = [f"t={t:.2f}s" for t in np.asarray(traj.time)[:: args.every]]
    render.write_strip(frames, os.path.join(args.out, f"{args.name}_strip.png"), count=8, labels=times)
    info = dict(
        policy=os.path.relpath(os.path.abspath(args.policy), os.path.abspath(args.out)),
        coupling=args.coupling,
        noise_scale=args.noise_scale,
        seed=args.seed,
        start_index=args.start_index,
        ball_in_cup=bool(sig.success),
        physics=physics.resolve(args.physics),
        backend=backend,
        frames=len(frames),
        fps=fps,
    )
    with open(os.path.join(args.out, f"{args.name}.json"), "w") as f:
        json.dump(info, f, indent=1)
    print(
        f"wrote {args.name}.gif ({len(frames)} frames, {fps:g} fps, {backend}) and {args.name}_strip.png; "
        f"ball in cup: {info['ball_in_cup']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
