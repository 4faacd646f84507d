"""A teacher demonstration, made honestly in simulation (the paper imitated a motion-captured human).

We have no motion capture. Instead a human-like cup path is searched for with an idealised kinematic
cup, no arm: the shipped model's own cup, ball and string (copied from ``assets/ballcup.xml`` at load
time, so the geometry is identical) with the cup on three stiff position-servoed slide joints,
gravity-compensated. The path is planar (x-z), a clamped cubic spline (at rest at both ends) from the
cup's home through 4 via points at 0.4, 0.8, 1.2 and 1.6 s, then held; its 8 offsets (within 0.25 m)
are searched by a cross-entropy method (C MuJoCo, ``mujoco.rollout`` on all cores) that scores the
ball's passage through the rim plane (the task's reward), its ending inside the cup, and keeps the cup
within the arm's comfortable reach (the search is the package's cross-entropy strategy,
:mod:`mjx_ballcup.strategies.cem`, driven from here over C MuJoCo rollouts). The shipped demonstration is the best *near miss* the search met
(the ball comes down 6-10 cm from the cup's centre, "next to the cup"), see :func:`search`. It is
recorded as a motion-capture system would: the cup's actual (not commanded) position and the ball's,
at 120 Hz, with 0.3 mm Gaussian marker noise.

The robot then imitates the cup path through its own arm and controller, which track it imperfectly,
and its first attempt misses, as in the paper.
"""

from __future__ import annotations

import json
import os
import re
import time
import zipfile
from importlib import resources
from typing import NamedTuple

import mujoco
import numpy as np

from mjx_ballcup import env as env_lib

KNOT_TIMES = np.array([0.0, 0.4, 0.8, 1.2, 1.6])
DURATION = 2.0  # recorded seconds: 1.6 s of movement, then the cup held still
MOCAP_RATE = 120.0
MARKER_NOISE = 3e-4
DATA_FILE = "demonstration.npz"


class DemoData(NamedTuple):
    time: np.ndarray  # (T,) s
    cup: np.ndarray  # (T, 3) cup frame origin (inner bottom centre), world
    ball: np.ndarray  # (T, 3) ball centre, world
    meta: dict


def kinematic_cup_xml(ballcup_xml: str | None = None) -> str:
    """The MJCF of the kinematic cup: the shipped model's cup, ball, string and options, no arm."""
    if ballcup_xml is None:
        ballcup_xml = (resources.files("mjx_ballcup") / "assets" / env_lib.DEFAULT_XML).read_text()
    def block(pattern):
        m = re.search(pattern, ballcup_xml, re.S)
        if m is None:
            raise ValueError(f"the ballcup MJCF has no block matching {pattern!r}")
        return m.group(0)

    option = block(r"<option.*?</option>")
    default = block(r"<default>.*?</default>\s*</default>")
    cup = block(r'<body name="cup".*?</body>')
    ball = block(r'<body name="ball".*?</body>')
    tendon = block(r"<tendon>.*?</tendon>")
    cup = re.sub(r'<body name="cup" pos="[^"]*"', '<body name="cup" pos="0 0 0"', cup)
    return f"""<mujoco model="kinematic_cup">
  <compiler angle="radian" autolimits="true"/>
  {option}
  {default}
  <worldbody>
    <body name="cup_carrier" pos="CUP_HOME" gravcomp="1">
      <inertial pos="0 0 0" mass="1.0" diaginertia="0.01 0.01 0.01"/>
      <joint name="cup_x" type="slide" axis="1 0 0" limited="false" damping="0" armature="0"/>
      <joint name="cup_y" type="slide" axis="0 1 0" limited="false" damping="0" armature="0"/>
      <joint name="cup_z" type="slide" axis="0 0 1" limited="false" damping="0" armature="0"/>
      {cup}
    </body>
    {ball}
  </worldbody>
  {tendon}
  <actuator>
    <position joint="cup_x" kp="6000" kv="150" ctrllimited="false"/>
    <position joint="cup_y" kp="6000" kv="150" ctrllimited="false"/>
    <position joint="cup_z" kp="6000" kv="150" ctrllimited="false"/>
  </actuator>
</mujoco>"""


class KinematicCup:
    """The kinematic-cup model, its start state (ball hanging at rest below the cup home)."""

    def __init__(self, env: env_lib.BallCup):
        self.env = env
        xml = kinematic_cup_xml().replace("CUP_HOME", " ".join(f"{v:.6f}" for v in env.cup_home_pos))
        m = mujoco.MjModel.from_xml_string(xml)
        self.model = m
        self.ball_qpos = m.jnt_qposadr[m.body("ball").jntadr[0]]
        d = mujoco.MjData(m)
        d.qpos[self.ball_qpos:self.ball_qpos + 3] = env.nominal_qpos[env.ball_qpos:env.ball_qpos + 3]
        d.qpos[self.ball_qpos + 3:self.ball_qpos + 7] = [1, 0, 0, 0]
        mujoco.mj_forward(m, d)
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.state0 = np.zeros(mujoco.mj_stateSize(m, self.spec))
        mujoco.mj_getState(m, d, self.state0, self.spec)

    def simulate(self, commands: np.ndarray, nthread: int | None = None):
        """Run command sequences (B, steps, 3) of cup offsets; return cup and ball positions (B, steps, 3)."""
        from mujoco import rollout

        m = self.model
        b, steps, _ = commands.shape
        nthread = nthread or os.cpu_count() or 1
        datas = [mujoco.MjData(m) for _ in range(nthread)]
        init = np.tile(self.state0, (b, 1))
        state, _ = rollout.rollout(m, datas, init, commands)
        qpos = state[..., 1:1 + m.nq]  # FULLPHYSICS state: time, qpos, qvel, ...
        # the cup site sits at the carrier's origin, the ball site at the ball's centre
        return self.env.cup_home_pos + qpos[..., :3], qpos[..., self.ball_qpos:self.ball_qpos + 3]


def clamped_spline(knot_t: np.ndarray, knot_x: np.ndarray, t: np.ndarray):
    """Clamped cubic spline (zero end velocities) through knots; knot_x (n, D); returns x, xd, xdd at t."""
    n = len(knot_t)
    h = np.diff(knot_t)
    # second derivatives M: standard tridiagonal system with clamped ends
    a = np.zeros((n, n))
    rhs = np.zeros((n,) + knot_x.shape[1:])
    dx = np.diff(knot_x, axis=0) / h[:, None]
    a[0, 0], a[0, 1] = 2 * h[0], h[0]
    rhs[0] = 6 * (dx[0] - 0.0)
    a[-1, -2], a[-1, -1] = h[-1], 2 * h[-1]
    rhs[-1] = 6 * (0.0 - dx[-1])
    for i in range(1, n - 1):
        a[i, i - 1], a[i, i], a[i, i + 1] = h[i - 1], 2 * (h[i - 1] + h[i]), h[i]
        rhs[i] = 6 * (dx[i] - dx[i - 1])
    mm = np.linalg.solve(a, rhs)
    tc = np.clip(t, knot_t[0], knot_t[-1])
    j = np.clip(np.searchsorted(knot_t, tc, side="right") - 1, 0, n - 2)
    t0, hj = knot_t[j], h[j]
    u = (tc - t0)[:, None]
    x0, x1, m0, m1 = knot_x[j], knot_x[j + 1], mm[j], mm[j + 1]
    hh = hj[:, None]
    x = (m0 * (hh - u) ** 3 + m1 * u**3) / (6 * hh) + (x0 / hh - m0 * hh / 6) * (hh - u) + (x1 / hh - m1 * hh / 6) * u
    xd = (-m0 * (hh - u) ** 2 + m1 * u**2) / (2 * hh) - (x0 / hh - m0 * hh / 6) + (x1 / hh - m1 * hh / 6)
    xdd = (m0 * (hh - u) + m1 * u) / hh
    after = (t > knot_t[-1])[:, None]
    return np.where(after, knot_x[-1], x), np.where(after, 0.0, xd), np.where(after, 0.0, xdd)


def cup_path(params: np.ndarray, t: np.ndarray):
    """Planar cup offsets (x, 0, z) for 8 spline numbers (4 via points x, z), at times t: x, xd, xdd (T, 3)."""
    via = np.asarray(params, np.float64).reshape(4, 2)
    knots = np.zeros((5, 3))
    knots[1:, 0], knots[1:, 2] = via[:, 0], via[:, 1]
    return clamped_spline(KNOT_TIMES, knots, t)


MAX_REACH = 0.58  # m from the shoulder: the arm reaches 0.70 m, keep the path away from full extension


def score(env: env_lib.BallCup, cup, ball):
    """Search objective (higher is better) of cup/ball positions (B, T, 3): the task's log-reward at the
    best downward rim crossing, a bonus for ending in the cup, shaping by the closest approach to the
    rim's centre from above when there is no crossing, and a penalty for leaving the arm's comfortable
    workspace (farther than MAX_REACH from the shoulder), since the robot will imitate the path."""
    g = env.geometry
    shoulder = np.asarray(env.mj_model.body("upper_arm").pos)
    excess = np.maximum(np.linalg.norm(cup - shoulder, axis=-1) - MAX_REACH, 0.0).max(axis=1)
    height = ball[..., 2] - cup[..., 2] - g.cup_depth
    crossed = (height[:, :-1] > 0) & (height[:, 1:] <= 0)
    d2 = np.sum((cup[:, 1:, :2] - ball[:, 1:, :2]) ** 2, axis=-1)
    best = np.where(crossed, -10000.0 * d2, -np.inf).max(axis=1)
    rim = cup + np.array([0, 0, g.cup_depth + 0.05])
    approach = np.min(np.sum((ball - rim) ** 2, axis=-1), axis=1)
    final = ball[:, -1] - cup[:, -1]
    inside = (final[:, 2] > 0) & (final[:, 2] < g.cup_depth) & (np.linalg.norm(final[:, :2], axis=1) < g.cup_inner_radius)
    total = np.where(np.isfinite(best), best, -1000.0 - 1000.0 * approach) + 20.0 * inside - 5000.0 * excess
    return total, inside & (excess == 0)


def rim_miss(env: env_lib.BallCup, cup_pos, ball_pos, cup_rot=None) -> np.ndarray:
    """Horizontal distance (m) between ball and cup where the ball first comes down through the rim plane, per
    rollout; NaN where it never does. cup_pos, ball_pos (..., T, 3); cup_rot (..., T, 3, 3) (the rim plane is the
    cup's) or None (an upright cup: the demonstration's kinematic cup). The distance is the task reward's, in the
    world's x-y plane."""
    cup_pos, ball_pos = np.asarray(cup_pos, np.float64), np.asarray(ball_pos, np.float64)
    rel = ball_pos - cup_pos
    local = rel if cup_rot is None else np.einsum("...ji,...j->...i", np.asarray(cup_rot, np.float64), rel)
    height = local[..., 2] - env.geometry.cup_depth
    crossed = (height[..., :-1] > 0) & (height[..., 1:] <= 0)
    first = np.argmax(crossed, axis=-1)
    dist = np.linalg.norm(rel[..., 1:, :2], axis=-1)
    miss = np.take_along_axis(dist, first[..., None], axis=-1)[..., 0]
    return np.where(crossed.any(axis=-1), miss, np.nan)


def search(env: env_lib.BallCup, *, iterations: int = 20, population: int = 400, elite: int = 40, seed: int = 0,
           limit: float = 0.25, select: str = "near_miss", miss_range=(0.06, 0.10), log=print):
    """Cross-entropy search for the 8 spline numbers. Returns (params (8,), history list of dicts).

    ``select="best"`` returns the best path found (the ball lands in the cup). ``select="near_miss"``
    (the default, the shipped demonstration) returns, among all candidates of the search, the best one
    whose ball passes the rim plane downward ``miss_range`` (m) from the cup's centre and does not end inside:
    a teacher who swings the ball up well and just misses, like the first attempts the paper's robot
    made after imitation. Imitation then gives a primitive that misses, and learning has to fix it.
    """
    if select not in ("best", "near_miss"):
        raise ValueError(f"select must be 'best' or 'near_miss', got {select!r}")
    if not 2 <= elite <= population:
        from mjx_ballcup.config import ConfigError

        raise ConfigError(f"--population ({population}) must be at least the search's elite ({elite}), and the "
                          "elite at least 2")
    import jax
    import jax.numpy as jnp

    from mjx_ballcup.strategies import cem
    from mjx_ballcup.types import Evaluation

    kin = KinematicCup(env)
    sim_dt = kin.model.opt.timestep
    steps = int(round(DURATION / sim_dt))
    t = np.arange(steps) * sim_dt
    key = jax.random.key(seed)
    mean = np.array([-0.1, 0.0, 0.1, 0.1, 0.1, 0.2, 0.0, 0.1])
    init_std = 0.1
    # elite std + 0.005 m: the search never collapses onto one path
    strategy = cem.make(cem.Config(sigma=(init_std,), elite_fraction=elite / population, std_add=0.005 / init_std),
                        8, population)
    params = strategy.default_params()
    state = strategy.init(key, jnp.asarray(mean, jnp.float32), params)
    history = []
    best_params, best_score = mean.copy(), -np.inf
    near_params, near_score = None, -np.inf
    for it in range(iterations):
        t0 = time.perf_counter()
        cand, state = strategy.ask(jax.random.fold_in(key, it), state, params)
        cand = np.clip(np.asarray(cand, np.float64), -limit, limit)
        cmds = np.stack([cup_path(c, t)[0] for c in cand])
        cup, ball = kin.simulate(cmds)
        s, inside = score(env, cup, ball)
        if select == "near_miss":
            miss = rim_miss(env, cup, ball)
            ok = ~np.isnan(miss) & ~inside & (miss > miss_range[0]) & (miss < miss_range[1])
            for i in np.flatnonzero(ok):
                if s[i] > near_score:
                    near_score, near_params = float(s[i]), cand[i].copy()
        order = np.argsort(-s)
        state, _ = strategy.tell(state, jnp.asarray(cand, jnp.float32),
                                 Evaluation(log_ret=jnp.asarray(s, jnp.float32), log_rewards=jnp.zeros((population, 1, 1))),
                                 params)
        if s[order[0]] > best_score:
            best_score, best_params = float(s[order[0]]), cand[order[0]].copy()
        row = dict(iteration=it, best=float(s[order[0]]), elite_mean=float(s[order[:elite]].mean()),
                   success_rate=float(inside.mean()), seconds=time.perf_counter() - t0)
        history.append(row)
        log(f"CEM {it:2d}: best score {row['best']:8.2f}, elite mean {row['elite_mean']:8.2f}, "
            f"in cup {100 * row['success_rate']:5.1f} % of candidates, {row['seconds']:.1f} s")
    if select == "near_miss":
        if near_params is None:
            raise RuntimeError(f"the search found no near miss in {miss_range} m; run more iterations or another seed")
        return near_params, history
    return best_params, history


def record(env: env_lib.BallCup, params: np.ndarray, *, seed: int = 0, noise: float = MARKER_NOISE) -> DemoData:
    """Play a spline with the kinematic cup and record cup and ball at 120 Hz with marker noise."""
    kin = KinematicCup(env)
    sim_dt = kin.model.opt.timestep
    steps = int(round(DURATION / sim_dt))
    t = np.arange(steps) * sim_dt
    cup, ball = kin.simulate(cup_path(params, t)[0][None])
    tq = np.arange(0.0, DURATION - sim_dt + 1e-9, 1.0 / MOCAP_RATE)
    interp = lambda x: np.stack([np.interp(tq, t, x[:, k]) for k in range(3)], -1)
    rng = np.random.default_rng(seed)
    cup_q = interp(cup[0]) + noise * rng.normal(size=(len(tq), 3))
    ball_q = interp(ball[0]) + noise * rng.normal(size=(len(tq), 3))
    s, inside = score(env, cup, ball)
    _, xd, xdd = cup_path(params, t)
    meta = dict(spline_params=[float(v) for v in params], knot_times=KNOT_TIMES.tolist(), duration_s=DURATION,
                rate_hz=MOCAP_RATE, marker_noise_m=noise, ball_in_cup=bool(inside[0]), score=float(s[0]),
                peak_speed_m_s=float(np.linalg.norm(xd, axis=1).max()),
                peak_acc_m_s2=float(np.linalg.norm(xdd, axis=1).max()))
    return DemoData(time=tq, cup=cup_q, ball=ball_q, meta=meta)


def save(path: str, demo: DemoData) -> None:
    np.savez_compressed(path, time=demo.time, cup=demo.cup, ball=demo.ball, meta=json.dumps(demo.meta))


def npz_problem(exc: BaseException) -> str:
    """What is wrong with a file np.load(allow_pickle=False) refused, in words (one home for .npz inputs)."""
    if isinstance(exc, zipfile.BadZipFile) or isinstance(exc, EOFError):
        return f"a truncated or damaged .npz archive ({exc})"
    if isinstance(exc, ValueError) and "pickle" in str(exc):
        return "not an .npz archive (unknown format)"
    if isinstance(exc, KeyError):
        return f"a field is missing ({exc})"
    return f"{type(exc).__name__}: {exc}"


SHIPPED = ("demonstration", "demonstration_far")  # mjx_ballcup/data/NAME.npz (docs/demonstrations.md)


def resolve(path: str | None) -> str:
    """A demonstration file's path as given, or a shipped demonstration's by its name (when no such file exists);
    None: the shipped near miss."""
    if path is None:
        path = DATA_FILE.removesuffix(".npz")
    if not os.path.exists(path) and path in SHIPPED:
        return str(resources.files("mjx_ballcup") / "data" / f"{path}.npz")
    return path


def load(path: str | None = None) -> DemoData:
    """Load a demonstration file, or a shipped one by its name (:data:`SHIPPED`; None: the near miss); a broken
    file gives a clear error."""
    from mjx_ballcup.imitation import DemonstrationError, validate

    path = resolve(path)
    if not os.path.exists(path):
        raise DemonstrationError(f"no demonstration file at {path!r} (make one with `mjx-ballcup make-demo`)")
    try:
        with np.load(path, allow_pickle=False) as f:
            time_, cup, ball, meta = f["time"], f["cup"], f["ball"], json.loads(str(f["meta"]))
    except (OSError, ValueError, KeyError, json.JSONDecodeError, EOFError, zipfile.BadZipFile) as exc:
        raise DemonstrationError(f"{path!r} is not a readable demonstration file "
                                 f"(expected an .npz with time, cup, ball, meta): {npz_problem(exc)}") from None
    validate(time_, cup, num_dofs=3, name=f"{path} (cup)")
    validate(time_, ball, num_dofs=3, name=f"{path} (ball)")
    for name, a in (("cup", cup), ("ball", ball)):
        far = float(np.max(np.abs(a), initial=0.0))
        if far > env_lib.MAX_POSITION:
            raise DemonstrationError(f"{path!r}: the {name} path reaches {far:.3g} from the arm's base, beyond "
                                     f"{env_lib.MAX_POSITION:g} m: positions must be in metres (millimetres?)")
    return DemoData(time=time_, cup=cup, ball=ball, meta=meta)


def make(out: str, *, iterations: int = 15, population: int = 400, elite: int = 40, seed: int = 0,
         select: str = "near_miss", miss_range=(0.06, 0.10), command: str = "", log=print) -> DemoData:
    """Search, record and write a demonstration: ``out`` (.npz), a markdown note and a figure beside it."""
    env = env_lib.load()
    params, history = search(env, iterations=iterations, population=population, elite=elite, seed=seed,
                             select=select, miss_range=miss_range, log=log)
    demo = record(env, params, seed=seed)
    demo.meta.update(search=dict(iterations=iterations, population=population, elite=elite, seed=seed,
                                 select=select, miss_range=list(miss_range), history=history))
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    save(out, demo)
    stem = os.path.splitext(out)[0]
    with open(stem + ".md", "w") as f:
        shown = {k: v for k, v in demo.meta.items() if k != "search"}
        f.write(__doc__.strip() + "\n\n## This file\n\n```\n" + json.dumps(shown, indent=1) + "\n```\n\n"
                + (f"Made with: `{command}`; " if command else "") + "the search history is in the .npz meta.\n")
    plot(stem + ".png", demo)
    return demo


def plot(path: str, demo: DemoData) -> None:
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
