"""The Ball-in-a-Cup task (paper §IV-A): model loading, initial conditions, reward and success.

Notation (world frame, metres): the cup frame sits at the centre of the cup's inner bottom face, its z
axis along the cup's opening; the rim plane is ``z_cup = depth``. The ball hangs from the string anchor
under the cup on a string of length ``L`` (a spatial tendon, slack below ``L``).

Reward (paper §IV-A): ``r_t = exp(-alpha ((x_c - x_b)^2 + (y_c - y_b)^2))`` at the control step where the
ball centre crosses the rim plane moving downward, 0 at all other steps; the return is the mean reward
over the episode, ``R = (1/T) sum_t r_t``. Success: at the end of the episode the ball centre is inside the
cup (between the bottom and the rim plane, within the inner radius, in the cup's frame).
"""

from __future__ import annotations

import dataclasses
import functools
from importlib import resources
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_ballcup import perception as perception_lib
from mjx_ballcup import uncertainty
from mjx_ballcup.physics import mjx as mjx_physics
from mjx_ballcup.types import Arm, ArmKinematics, EffectorTarget, Policy, Task

NUM_ARM_DOFS = 7
# an absurd rollout (flagged, weight 0 in learning, like a diverged one): the commanded cup position farther than
# MAX_TARGET_DISTANCE from the shoulder, or some joint torque at its limit in more than MAX_SATURATED_SHARE of the
# control steps. Measured here: the cup reaches at most 0.68 m from the shoulder; tuned and learned couplings at 5x
# the paper's noise command up to 1.5 m and saturate up to 73 % of an episode on their worst starts (64 starts);
# a policy with w x 10 saturates 97 % and commands 7 m, w x 1e4 saturates 100 % and commands 6 km.
MAX_TARGET_DISTANCE = 3.0  # m from the shoulder, > 4 x the arm's reach
MAX_SATURATED_SHARE = 0.9
DEFAULT_XML = "ballcup.xml"

from mjx_ballcup.paper import ALPHA, PAPER_POS_STD, PAPER_VEL_STD  # noqa: E402  (re-exported: the task's numbers)


class TaskParams(NamedTuple):
    """Traced numbers of the task (a sweep over them never recompiles)."""

    alpha: jax.Array | float = ALPHA  # () reward sharpness, 1/m^2
    pos_std: jax.Array | float = PAPER_POS_STD  # () std of the ball's initial x, y offset, m
    vel_std: jax.Array | float = PAPER_VEL_STD  # () std of the ball's initial x, y velocity, m/s
    # the camera's and the tracker's numbers (used where the task is perceived: perception.wrap)
    perception: perception_lib.PerceptionParams = perception_lib.PerceptionParams()
    # the uncertain model's stds (used where the task's model is uncertain: mjx_ballcup.uncertainty)
    model: uncertainty.ModelParams = uncertainty.ModelParams()


def noise(scale, alpha=ALPHA, perception: perception_lib.PerceptionParams | None = None,
          model: uncertainty.ModelParams | None = None) -> TaskParams:
    """The task's numbers with the ball's start perturbed at ``scale`` times the paper's training stds (and the
    perception's numbers where the task is perceived, the model's stds where it is uncertain)."""
    p = perception_lib.PerceptionParams() if perception is None else perception
    u = uncertainty.ModelParams() if model is None else model
    return TaskParams(alpha=jnp.float32(alpha), pos_std=jnp.float32(PAPER_POS_STD * scale),
                      vel_std=jnp.float32(PAPER_VEL_STD * scale),
                      perception=perception_lib.PerceptionParams(*(jnp.float32(x) for x in p)),
                      model=uncertainty.ModelParams(*(None if x is None else jnp.float32(x) for x in u)))


def describe_noise(scale) -> str:
    """Human-readable std of a noise scale, e.g. 'x2 (0.02 m, 0.2 m/s)'; of a range (LOW, HIGH) of scales, each
    start's drawn uniformly between them, e.g. 'x0-8 per start (up to 0.08 m, 0.8 m/s)'."""
    if isinstance(scale, tuple):
        lo, hi = scale
        return f"x{lo:g}-{hi:g} per start (up to {PAPER_POS_STD * hi:g} m, {PAPER_VEL_STD * hi:g} m/s)"
    return f"x{scale:g} ({PAPER_POS_STD * scale:g} m, {PAPER_VEL_STD * scale:g} m/s)"


@dataclasses.dataclass(frozen=True)
class Geometry:
    """Cup and string dimensions read from the model (so a modified MJCF stays consistent)."""

    cup_inner_radius: float  # distance from the cup axis to the inner wall faces
    cup_wall_thickness: float
    cup_depth: float  # height of the rim plane above the inner bottom
    ball_radius: float
    string_length: float  # the tendon's upper limit L
    rest_length: float  # the string's length with the ball hanging at rest (L plus the sag of the soft limit)


# m: no point of the task (the cup's path, the ball's, a primitive's start and goal) lies this far from the arm's
# base (its reach is about 1.2 m): a position beyond it is in other units (millimetres) or garbage
MAX_POSITION = 5.0


class ModelError(ValueError):
    """A task model (``--task.xml``) that MuJoCo cannot load, or that lacks what the task needs."""


class BallCup:
    """The compiled MuJoCo model, its MJX twin, ids, geometry and the nominal start state.

    Static (hashable by identity): build it once and close jitted functions over it.

    Args:
      xml_path: an MJCF file; the shipped ``assets/ballcup.xml`` by default.
      solver_iterations, ls_iterations: override the MJCF's Newton iterations (for benchmarks and
        agreement studies); None keeps the file's.
    """

    def __init__(self, xml_path: str | None = None, *, solver_iterations: int | None = None,
                 ls_iterations: int | None = None):
        if xml_path is None:
            xml_path = str(resources.files("mjx_ballcup") / "assets" / DEFAULT_XML)
        try:
            self.mj_model = mujoco.MjModel.from_xml_path(xml_path)
        except ValueError as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelError(f"could not load the Ball-in-a-Cup model {xml_path!r} (--task.xml): {first}") from None
        m = self.mj_model
        if solver_iterations is not None:
            m.opt.iterations = int(solver_iterations)
        if ls_iterations is not None:
            m.opt.ls_iterations = int(ls_iterations)
        self.xml_path = xml_path
        for kind, name in [("site", "cup"), ("site", "rim"), ("site", "string_anchor"), ("site", "ball"),
                           ("body", "cup"), ("body", "ball"), ("tendon", "string"), ("key", "home")]:
            if mujoco.mj_name2id(m, getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}"), name) < 0:
                raise ModelError(f"{xml_path!r} has no {kind} named {name!r}, which the task needs")
        if m.nu != NUM_ARM_DOFS or m.nv != NUM_ARM_DOFS + 6:
            raise ModelError(f"expected a 7-DOF torque-driven arm and a free ball (nv=13, nu=7); got nv={m.nv}, "
                             f"nu={m.nu}")
        self.cup_site = m.site("cup").id
        self.rim_site = m.site("rim").id
        self.anchor_site = m.site("string_anchor").id
        self.ball_site = m.site("ball").id
        self.cup_body = m.body("cup").id
        self.ball_body = m.body("ball").id
        self.string_tendon = m.tendon("string").id
        self.ball_qpos = m.jnt_qposadr[m.body("ball").jntadr[0]]  # first of 7 (pos, quat)
        self.ball_dof = m.jnt_dofadr[m.body("ball").jntadr[0]]  # first of 6 (lin vel, ang vel)
        self.torque_limit = np.asarray(m.actuator_ctrlrange[:, 1], np.float32)
        self.shoulder = np.asarray(m.body_pos[m.jnt_bodyid[0]], np.float32)  # the first joint's body, world
        self.joint_range = np.asarray(m.jnt_range[:NUM_ARM_DOFS], np.float32)
        self.timestep = float(m.opt.timestep)

        data = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, data, m.key("home").id)
        mujoco.mj_forward(m, data)
        self.geometry = self._read_geometry(data)
        self._settle_ball(data)
        self.nominal_qpos = data.qpos.copy()
        self.nominal_qvel = data.qvel.copy()
        self.arm_home = data.qpos[:NUM_ARM_DOFS].astype(np.float32).copy()
        self.cup_home_pos = data.site_xpos[self.cup_site].astype(np.float32).copy()
        self.cup_home_rot = data.site_xmat[self.cup_site].reshape(3, 3).astype(np.float32).copy()
        self.anchor_home = data.site_xpos[self.anchor_site].astype(np.float32).copy()
        self.num_arm_dofs = NUM_ARM_DOFS
        self.arm = Arm(home_q=self.arm_home, home_rot=self.cup_home_rot, torque_limit=self.torque_limit)
        self.mjx_model = mjx_physics.put_model(m)
        self.mjx_data0 = mjx_physics.put_data(m, data)

    def _read_geometry(self, data) -> Geometry:
        m = self.mj_model
        walls = [g for g in range(m.ngeom) if m.geom(g).name.startswith("cup_wall")]
        if not walls:
            raise ValueError("the cup has no geoms named cup_wall*")
        radial = [np.linalg.norm(m.geom_pos[g][:2]) for g in walls]
        thick = float(2 * m.geom_size[walls[0]][0])
        r_in = float(np.mean(radial) - thick / 2)
        ball_geom = [g for g in range(m.ngeom) if m.geom_bodyid[g] == self.ball_body][0]
        rim_local = m.site_pos[self.rim_site]
        return Geometry(cup_inner_radius=r_in, cup_wall_thickness=thick, cup_depth=float(rim_local[2]),
                        ball_radius=float(m.geom_size[ball_geom][0]),
                        string_length=float(m.tendon_range[m.tendon("string").id][1]), rest_length=float("nan"))

    def _settle_ball(self, data) -> None:
        """Hang the ball straight below the anchor and let the soft string limit settle, arm held fixed."""
        m = self.mj_model
        arm_q = data.qpos[:NUM_ARM_DOFS].copy()
        anchor = data.site_xpos[self.anchor_site].copy()
        data.qpos[self.ball_qpos:self.ball_qpos + 3] = anchor - np.array([0, 0, self.geometry.string_length])
        data.qpos[self.ball_qpos + 3:self.ball_qpos + 7] = [1, 0, 0, 0]
        data.qvel[:] = 0
        for _ in range(1500):
            mujoco.mj_step(m, data)
            data.qpos[:NUM_ARM_DOFS] = arm_q
            data.qvel[:NUM_ARM_DOFS] = 0
        data.qvel[:] = 0
        data.qpos[self.ball_qpos:self.ball_qpos + 2] = anchor[:2]
        mujoco.mj_forward(m, data)
        rest = float(np.linalg.norm(data.site_xpos[self.ball_site] - anchor))
        self.geometry = dataclasses.replace(self.geometry, rest_length=rest)

    def __repr__(self) -> str:
        g = self.geometry
        return (f"BallCup(nq={self.mj_model.nq}, nv={self.mj_model.nv}, dt={self.timestep}, "
                f"cup r={g.cup_inner_radius:.3f} depth={g.cup_depth:.3f}, string L={g.string_length:.3f})")


def load(xml_path: str | None = None, solver_iterations: int | None = None,
         ls_iterations: int | None = None) -> BallCup:
    """Load (and cache) the task; the same arguments give the same object (however they are spelled: ``load()``
    and ``load(None)`` are one), so jit caches and the compiled programs keyed on it are shared."""
    return _load(xml_path, solver_iterations, ls_iterations)


@functools.lru_cache(maxsize=4)
def _load(xml_path, solver_iterations, ls_iterations) -> BallCup:
    return BallCup(xml_path, solver_iterations=solver_iterations, ls_iterations=ls_iterations)


def ball_offsets(key: jax.Array, params: TaskParams) -> tuple[jax.Array, jax.Array]:
    """Gaussian x, y offsets of the ball's initial position (m) and velocity (m/s); each of shape (2,)."""
    kp, kv = jax.random.split(key)
    dpos = params.pos_std * jax.random.normal(kp, (2,))
    dvel = params.vel_std * jax.random.normal(kv, (2,))
    return dpos, dvel


def place_ball(env: BallCup, dpos: jax.Array, dvel: jax.Array, string_change=0.0) -> tuple[jax.Array, jax.Array]:
    """Ball position and velocity for given x, y offsets, consistent with the string.

    The ball stays on the sphere of the rest length around the anchor (so the string is never longer than
    at rest, never beyond ``L``), below the anchor; its vertical velocity is chosen so that the string's
    length does not change (velocity tangent to that sphere). Offsets beyond 0.9 of the rest length are
    scaled back onto that radius (a 45-sigma event at the paper's stds).

    Args:
      dpos: (2,) x, y offset from straight below the anchor, m.
      dvel: (2,) x, y velocity, m/s.
      string_change: m, the string's length minus the model's (a drawn model's, :mod:`mjx_ballcup.uncertainty`):
        the rest length changes by as much.
    Returns:
      pos (3,), vel (3,) of the ball in world coordinates.
    """
    rest = env.geometry.rest_length + string_change
    rho = jnp.linalg.norm(dpos)
    dpos = dpos * jnp.minimum(1.0, 0.9 * rest / jnp.maximum(rho, 1e-12))
    dz = -jnp.sqrt(rest**2 - jnp.sum(dpos**2))  # below the anchor
    rel = jnp.concatenate([dpos, dz[None]])
    vz = -jnp.dot(dvel, dpos) / dz
    pos = jnp.asarray(env.anchor_home) + rel
    vel = jnp.concatenate([dvel, vz[None]])
    return pos, vel


def reset(key: jax.Array, env: BallCup, params: TaskParams = TaskParams(), string_change=0.0) :
    """The nominal start state (arm at home, ball at rest below the cup) with a perturbed ball; vmappable."""
    dpos, dvel = ball_offsets(key, params)
    return reset_from_offsets(env, dpos, dvel, string_change)


def reset_from_offsets(env: BallCup, dpos: jax.Array, dvel: jax.Array, string_change=0.0) :
    """The start state for given ball offsets, see :func:`place_ball`."""
    pos, vel = place_ball(env, dpos, dvel, string_change)
    d = env.mjx_data0
    qpos = d.qpos.at[env.ball_qpos:env.ball_qpos + 3].set(pos)
    qvel = d.qvel.at[env.ball_dof:env.ball_dof + 3].set(vel)
    return d.replace(qpos=qpos, qvel=qvel)


class TaskSignals(NamedTuple):
    """Per-rollout task outcome."""

    rewards: jax.Array  # (T,) r_t, non-zero only where the ball crossed the rim plane downward
    ret: jax.Array  # () mean reward over the episode (0 for a diverged rollout)
    log_ret: jax.Array  # () log of ret computed without underflow (-inf when ret is exactly 0)
    log_rewards: jax.Array  # (T,) log(r_t / T) without underflow (-inf where r_t = 0): sums to log_ret
    success: jax.Array  # () bool, the ball ends inside the cup (False for a diverged rollout)
    diverged: jax.Array  # () bool, non-finite state, absurd speed, the ball centre inside a wall, or absurd
    absurd: jax.Array  # () bool, targets beyond MAX_TARGET_DISTANCE or torques saturated beyond MAX_SATURATED_SHARE


def ball_in_cup_frame(cup_pos: jax.Array, cup_rot: jax.Array, ball_pos: jax.Array) -> jax.Array:
    """Ball centre in the cup's frame. cup_pos (..., 3), cup_rot (..., 3, 3), ball_pos (..., 3) -> (..., 3)."""
    return jnp.einsum("...ji,...j->...i", cup_rot, ball_pos - cup_pos)


def task_signals(env: BallCup, cup_pos, cup_rot, ball_pos, ball_vel, alpha=ALPHA, target_pos=None,
                 torque=None, cup_radius=None) -> TaskSignals:
    """Reward, return, success and divergence of one rollout; NaN-safe.

    Args:
      cup_pos: (T, 3) cup frame origin (inner bottom centre), world.
      cup_rot: (T, 3, 3) cup frame rotation (columns = cup axes in world).
      ball_pos, ball_vel: (T, 3) ball centre position and velocity, world.
      alpha: reward sharpness (1/m^2).
      target_pos, torque: optional (T, 3) commanded cup positions and (T, 7) applied torques: with them an
        absurd rollout (see MAX_TARGET_DISTANCE, MAX_SATURATED_SHARE) is flagged and counts as diverged.
      cup_radius: optional (T,) the cup's inner radius (a drawn model's, :mod:`mjx_ballcup.uncertainty`); None: the
        model's.
    """
    g = env.geometry
    radius = g.cup_inner_radius if cup_radius is None else cup_radius
    finite = (jnp.all(jnp.isfinite(cup_pos)) & jnp.all(jnp.isfinite(cup_rot))
              & jnp.all(jnp.isfinite(ball_pos)) & jnp.all(jnp.isfinite(ball_vel)))
    cup_pos = jnp.nan_to_num(cup_pos)
    cup_rot = jnp.nan_to_num(cup_rot)
    ball_pos = jnp.nan_to_num(ball_pos)
    ball_vel = jnp.nan_to_num(ball_vel)
    local = ball_in_cup_frame(cup_pos, cup_rot, ball_pos)  # (T, 3)
    height = local[:, 2] - g.cup_depth  # above the rim plane > 0
    radial = jnp.linalg.norm(local[:, :2], axis=-1)
    crossed = (height[:-1] > 0) & (height[1:] <= 0)
    crossed = jnp.concatenate([jnp.zeros((1,), bool), crossed])
    dist2 = jnp.sum((cup_pos[:, :2] - ball_pos[:, :2]) ** 2, axis=-1)
    rewards = jnp.where(crossed, jnp.exp(-alpha * dist2), 0.0)
    in_wall = (radial > radius) & (radial < radius + g.cup_wall_thickness) & (
        local[:, 2] > 0) & (height < 0)
    too_fast = jnp.any(jnp.linalg.norm(ball_vel, axis=-1) > 50.0)
    absurd = jnp.zeros((), bool)
    if target_pos is not None:
        reach = jnp.linalg.norm(jnp.nan_to_num(target_pos, nan=jnp.inf) - env.shoulder, axis=-1)
        absurd = absurd | jnp.any(reach > MAX_TARGET_DISTANCE)
    if torque is not None:
        at_limit = jnp.any(jnp.abs(jnp.nan_to_num(torque)) >= 0.999 * env.torque_limit, axis=-1)
        absurd = absurd | (jnp.mean(at_limit) > MAX_SATURATED_SHARE)
    diverged = (~finite) | jnp.any(in_wall) | too_fast | absurd
    final = local[-1]
    inside = (final[2] > 0) & (final[2] < g.cup_depth) & (jnp.linalg.norm(final[:2]) < (
        radius if cup_radius is None else cup_radius[-1]))
    rewards = jnp.where(diverged, 0.0, rewards)
    ret = jnp.mean(rewards)
    log_r = jnp.where(crossed & ~diverged, -alpha * dist2, -jnp.inf)
    log_r = log_r - jnp.log(rewards.shape[0])
    log_ret = jax.nn.logsumexp(log_r)
    log_ret = jnp.where(jnp.any(crossed) & ~diverged, log_ret, -jnp.inf)
    return TaskSignals(rewards=rewards, ret=ret, log_ret=log_ret, log_rewards=log_r, success=inside & ~diverged,
                       diverged=diverged, absurd=absurd)


# ------------------------------------------------------------------------------ what the rollout engine sees


class Observation(NamedTuple):
    """What a policy sees at each control step (world frame)."""

    time: jax.Array  # () seconds since the start of the rollout
    cup_pos: jax.Array  # (3,)
    cup_vel: jax.Array  # (3,)
    ball_pos: jax.Array  # (3,)
    ball_vel: jax.Array  # (3,)


class Trajectory(NamedTuple):
    """Per-control-step record of one rollout (state at the start of each control step)."""

    time: jax.Array  # (T,)
    cup_pos: jax.Array  # (T, 3)
    cup_vel: jax.Array  # (T, 3)
    cup_rot: jax.Array  # (T, 3, 3)
    ball_pos: jax.Array  # (T, 3)
    ball_vel: jax.Array  # (T, 3)
    target_pos: jax.Array  # (T, 3) the policy's desired cup position
    torque: jax.Array  # (T, 7) applied joint torques
    qpos: jax.Array | None  # (T, nq) after the step, if the task was made with record_qpos
    cup_radius: jax.Array | None = None  # (T,) the cup's inner radius where the model draws it (with_cup_radius)


def with_cup_radius(traj: Trajectory, model) -> Trajectory:
    """``traj`` carrying its rollout's drawn cup radius (``model``: a :class:`mjx_ballcup.uncertainty.ModelDraw`,
    or None) for the success test; unchanged where the radius is not drawn."""
    if model is None or model.cup_radius is None:
        return traj
    return traj._replace(cup_radius=jnp.broadcast_to(model.cup_radius, traj.time.shape))


def perceived(policy: Policy, control_dt: float) -> Policy:
    """``policy`` seeing the ball through the camera and the tracker (:func:`mjx_ballcup.perception.wrap`); the
    cup's own state (the arm's joint sensors) stays exact. Its params: ``perception.Sensed(params, camera)``."""
    return perception_lib.wrap(policy, control_dt, lambda o: (o.ball_pos, o.ball_vel),
                               lambda o, pos, vel: o._replace(ball_pos=pos, ball_vel=vel))


def external_variable(obs: Observation):
    """The coupling's external variable y = ball - cup and its velocity (the paper uses hand - ball)."""
    return obs.ball_pos - obs.cup_pos, obs.ball_vel - obs.cup_vel


def make_task(env: BallCup, *, record_qpos: bool = False) -> Task:
    """Ball-in-a-Cup behind :class:`mjx_ballcup.types.Task`: the cup is the effector, the ball is observed."""
    b = env.ball_dof

    def observe(d, kin: ArmKinematics) -> Observation:
        return Observation(time=d.time, cup_pos=kin.pos, cup_vel=kin.vel, ball_pos=d.site_xpos[env.ball_site],
                           ball_vel=d.qvel[b:b + 3])

    def record(obs: Observation, kin: ArmKinematics, target: EffectorTarget, tau, d_next) -> Trajectory:
        return Trajectory(time=obs.time, cup_pos=obs.cup_pos, cup_vel=obs.cup_vel, cup_rot=kin.rot,
                          ball_pos=obs.ball_pos, ball_vel=obs.ball_vel, target_pos=target.pos, torque=tau,
                          qpos=d_next.qpos if record_qpos else None)

    return Task(arm=env.arm, observe=observe, record=record)


def signals(env: BallCup, traj: Trajectory, alpha=ALPHA) -> TaskSignals:
    """Task signals of one trajectory (vmap for a batch)."""
    return task_signals(env, traj.cup_pos, traj.cup_rot, traj.ball_pos, traj.ball_vel, alpha, traj.target_pos,
                        traj.torque, traj.cup_radius)


def hold_policy(env: BallCup):
    """Hold the cup at its home position (a fixed policy for tests and benchmarks); params: (3,) offset."""
    home = jnp.asarray(env.cup_home_pos)
    zero = jnp.zeros(3)
    return Policy(init_fn=lambda params, obs: (),
                  step_fn=lambda s, obs, params: (s, EffectorTarget(home + params, zero, zero)))


def circle_policy(env: BallCup, radius: float = 0.05, period: float = 1.0):
    """The cup on a vertical circle (x-z plane) through its home position; params: () radius scale."""
    home = jnp.asarray(env.cup_home_pos)
    w = 2 * jnp.pi / period

    def step_fn(s, obs, params):
        r = radius * params
        t = obs.time
        # a circle centred at home - (r, 0, 0), through home at t = 0
        pos = home + r * jnp.array([jnp.cos(w * t) - 1.0, 0.0, jnp.sin(w * t)])
        vel = r * w * jnp.array([-jnp.sin(w * t), 0.0, jnp.cos(w * t)])
        acc = -r * w**2 * jnp.array([jnp.cos(w * t), 0.0, jnp.sin(w * t)])
        return s, EffectorTarget(pos, vel, acc)

    return Policy(init_fn=lambda params, obs: (), step_fn=step_fn)


def make_rollout(env: BallCup, policy, config=None, *, backend: str | None = None, record_qpos: bool = False,
                 reuse_kinematics: bool = True, c_engine: str | None = None):
    """The closed-loop rollout of ``policy`` on this task with the chosen physics backend (one instance; None: the
    default, :data:`mjx_ballcup.physics.DEFAULT`; ``c_engine``: the C backend's engine)."""
    from mjx_ballcup import physics, rollout

    backend = physics.DEFAULT if backend is None else backend
    config = rollout.RolloutConfig() if config is None else config
    phys = physics.make(backend, env, config.control_dt, reuse_kinematics=reuse_kinematics, c_engine=c_engine)
    return rollout.make_rollout(phys, make_task(env, record_qpos=record_qpos), policy, config)
