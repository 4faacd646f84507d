"""Figures of a run folder: the learning curves of every metrics.csv (``mjx-ballcup plot``), the cup's and the ball's
paths of a batch of rollouts (``mjx-ballcup rollout``). A study's figures are :mod:`mjx_ballcup.report`'s."""

from __future__ import annotations

import csv
import os


def _positive(rows: list[dict], key: str) -> list[float]:
    """The column ``key`` for a log axis: a return of zero (no ball near the cup) is a gap, not a cliff."""
    return [float(r[key]) if float(r[key]) > 0 else float("nan") for r in rows]


def run_folder_curves(run: str) -> list[str]:
    """learning_curve.png beside every metrics.csv under ``run`` (checkpoints skipped); the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    for root, _, files in sorted(os.walk(run)):
        if "metrics.csv" not in files or "checkpoints" in root.split(os.sep):
            continue
        with open(os.path.join(root, "metrics.csv")) as f:
            rows = list(csv.DictReader(f))
        if not rows:
            continue
        seeds = sorted({int(r.get("seed", 0) or 0) for r in rows})
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
        for s in seeds:
            rr = [r for r in rows if int(r.get("seed", 0) or 0) == s]
            trials = [int(r["trials"]) for r in rr]
            lab = "" if len(seeds) == 1 else f" (seed {s})"
            ax[0].loglog(trials, _positive(rr, "mean_policy_return"), label=f"mean policy{lab}")
            ax[1].plot(trials, [float(r["mean_policy_success"]) for r in rr], label=f"mean policy{lab}")
            if len(seeds) == 1:
                ax[0].loglog(trials, _positive(rr, "mean_return"), label="exploration rollouts")
                ax[1].plot(trials, [float(r["success_rate"]) for r in rr], label="exploration rollouts")
        name = os.path.relpath(root, run)
        ax[0].set(xlabel="trials (rollouts)", ylabel="return (a gap: zero)", title=name)
        ax[1].set(xlabel="trials (rollouts)", ylabel="success rate", ylim=(-0.05, 1.05))
        for a in ax:
            a.legend(fontsize=8)
        fig.tight_layout()
        out = os.path.join(root, "learning_curve.png")
        fig.savefig(out, dpi=110)
        plt.close(fig)
        made.append(out)
    return made


def paths(path, traj, title="", max_lines=16):
    """The cup's (blue) and the ball's (orange) paths of up to ``max_lines`` rollouts: x-z plane and x, y, z in time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cup, ball, t = np.asarray(traj.cup_pos), np.asarray(traj.ball_pos), np.asarray(traj.time)[0]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    for b in range(min(max_lines, cup.shape[0])):
        axes[0].plot(cup[b, :, 0], cup[b, :, 2], "C0", lw=1, alpha=0.7)
        axes[0].plot(ball[b, :, 0], ball[b, :, 2], "C1", lw=0.8, alpha=0.6)
        for k in range(3):
            axes[k + 1].plot(t, cup[b, :, k], "C0", lw=1, alpha=0.7)
            axes[k + 1].plot(t, ball[b, :, k], "C1", lw=0.8, alpha=0.6)
    axes[0].set(xlabel="x (m)", ylabel="z (m)", title="paths in the x-z plane (cup blue, ball orange)")
    axes[0].set_aspect("equal", adjustable="datalim")
    for k, name in enumerate("xyz"):
        axes[k + 1].set(xlabel="time (s)", ylabel=f"{name} (m)", title=f"{name}: cup (blue), ball (orange)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig5_start(env, coupled, policies: dict, *, seed: int, noise_scale: float = 1.0, tries: int = 64,
               backend: str = "auto") -> tuple[int, str]:
    """The start of the paper's Fig. 5, by a fixed rule: the first of ``tries`` perturbed starts of ``seed`` (x
    ``noise_scale``) on which policies['none'] misses and policies['learned'] catches; (index, the rule it met)."""
    import jax

    from mjx_ballcup import build
    from mjx_ballcup import env as env_lib

    keys = jax.random.split(jax.random.key(seed), tries)
    task = env_lib.noise(noise_scale)
    first_miss = None
    for i in range(tries):
        d0 = env_lib.reset(keys[i], env, task)
        if bool(build.nominal_rollout(env, coupled, policies["none"], data0=d0, backend=backend)[1].success):
            continue
        first_miss = i if first_miss is None else first_miss
        if bool(build.nominal_rollout(env, coupled, policies["learned"], data0=d0, backend=backend)[1].success):
            return i, "uncoupled misses, learned catches"
    if first_miss is None:
        return 0, f"no start of the first {tries} where the uncoupled primitive misses"
    return first_miss, f"uncoupled misses (no start of the first {tries} where learned catches)"


def trajectories(path: str, env, coupled, policies: dict, *, seed: int, noise_scale: float = 1.0,
                 backend: str = "auto", tries: int = 64) -> dict:
    """The paper's Fig. 5: the cup's and the ball's x, y, z over time under each of ``policies`` ({name:
    PolicyParams}, with 'none' and 'learned') from one perturbed start (:func:`fig5_start`); writes ``path`` (PNG)
    and the paths beside it (.npz); returns {start_index, rule, success: {name: bool}}."""
    import jax
    import matplotlib
    import numpy as np

    from mjx_ballcup import build
    from mjx_ballcup import env as env_lib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pick, rule = fig5_start(env, coupled, policies, seed=seed, noise_scale=noise_scale, tries=tries, backend=backend)
    d0 = env_lib.reset(jax.random.split(jax.random.key(seed), tries)[pick], env, env_lib.noise(noise_scale))
    got = {}
    for name, params in policies.items():
        tr, sig = build.nominal_rollout(env, coupled, params, data0=d0, backend=backend)
        got[name] = (jax.device_get(tr), bool(sig.success))
    np.savez(os.path.splitext(path)[0] + ".npz", start_index=pick,
             **{f"{n}_{k}": np.asarray(getattr(t, k)) for n, (t, _) in got.items() for k in ("time", "cup_pos",
                                                                                           "ball_pos")})
    fig, ax = plt.subplots(1, 3, figsize=(15, 4), sharex=True)
    for i, (name, (t, ok)) in enumerate(got.items()):
        for k in range(3):
            ax[k].plot(t.time, np.asarray(t.cup_pos)[:, k], color=f"C{i}", label=f"cup, {name} coupling "
                       f"({'in' if ok else 'miss'})")
            ax[k].plot(t.time, np.asarray(t.ball_pos)[:, k], color=f"C{i}", ls="--", label=f"ball, {name}")
    for k, c in enumerate("xyz"):
        ax[k].set(xlabel="time (s)", ylabel=f"{c} (m)", title=c)
    ax[0].legend(fontsize=8)
    fig.suptitle(f"start {pick} of seed {seed} at x{noise_scale:g} noise ({rule}): cup solid, ball dashed")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return dict(start_index=pick, rule=rule, success={n: ok for n, (_, ok) in got.items()})
