"""The Ball-in-a-Cup task as a step-wise environment, shaped like Brax's ``Env`` and MuJoCo Playground's ``MjxEnv``.

    env = mb.make_env(mb.default_config())       # or make_env(cfg, action="target", reward="shaped", ...)
    state = jax.jit(env.reset)(key)              # State: pipeline_state, obs, reward, done, metrics, info
    state = jax.jit(env.step)(state, action)     # action: (env.action_size,) float32

The same task (model, start noise, reward, success), physics backend (``cfg.task.backend``: MJX or C MuJoCo, both
jittable and vmappable) and operational-space law as the episodic rollouts (:mod:`mjx_ballcup.rollout`): one ``step``
is one control step of that rollout's loop with the policy's effector target given from outside.

**Actions** (static, :data:`ACTIONS`):

- ``"acceleration"`` (3): the cup's commanded acceleration, ``accel_scale * clip(action, -1, 1)`` m/s^2 (world
  frame). The environment integrates a reference ``x, xd`` from the cup's start (semi-implicit Euler at the control
  rate, as the primitives integrate themselves) and hands the law the target ``(x, xd, a)``.
- ``"target"`` (9): the law's whole target, ``(pos - cup home, vel, acc)`` in m, m/s, m/s^2, unclipped: for residual
  learning on top of a primitive, and for replaying an episodic rollout's targets.

**Observation** (float32, :func:`observation_fields` names each entry): the episode's time over its duration; the
cup's position relative to its home and its velocity; the ball relative to the cup and its velocity as the coupling
sees them (through the camera and the tracker of :mod:`mjx_ballcup.perception` where ``cfg.task`` sets any of its
settings, else the simulator's); the acceleration reference ``x - home, xd`` (acceleration actions only); the arm's
joint positions relative to home and velocities. A non-finite state is observed as zeros (the episode ends there).

**Episode**: ``cfg.rollout.horizon`` steps (200 at 100 Hz: 2 s). The episodic task scores the states at the start of
each of its control steps, ``0 .. horizon - 1`` (:func:`mjx_ballcup.env.task_signals`); here state ``k`` is the one
after ``k`` steps, so the last step's action counts (its target's reach, its torque's saturation) but the state it
leads to does not. ``done`` after ``horizon`` steps (a true end: the time is in the observation) or at the step that
makes the rollout diverged (a non-finite state, the ball in a wall or faster than 50 m/s, a target beyond
:data:`mjx_ballcup.env.MAX_TARGET_DISTANCE`); the share of saturated steps is judged at the end, as the task does.

**Reward** (static, :data:`REWARDS`), per step, so that an episode's rewards sum to the quantity named:

- ``"paper"``: ``r_k / horizon`` where the ball crosses the rim plane downward between states ``k - 1`` and ``k``
  (``r_k = exp(-alpha |cup - ball|_xy^2)``, paper section IV-A), 0 elsewhere; the step that ends a diverged
  rollout returns minus what was given before. The episode's sum is the task's return, exactly.
- ``"shaped"``: the paper's term plus ``(shaping_weight * exp(-d^2 / (2 shaping_width^2)) + inside_weight *
  inside_k - saturation_weight * saturated) / horizon``, ``d`` the ball's distance from the centre of the cup's rim
  plane, ``inside_k`` whether the ball is in the cup at state ``k`` (the task's success test), ``saturated`` whether
  the step's torque reached a joint's limit, and the same cancellation on divergence: a dense pull towards the
  opening, a reward for staying in and a cost at the limits the task judges only at the end, so that step-based RL
  has a gradient before its first catch.

``metrics`` (summed over an episode by Brax's ``EpisodeWrapper``): ``success`` and ``return`` (the task's, 1 and
its return at the episode's last step, else 0) and ``diverged`` (1 at the step that ends a diverged rollout).
``info["rng"]`` is the key a fresh start is drawn with (:mod:`mjx_ballcup.rl` resets with it).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from mjx_ballcup import build, osc, perception
from mjx_ballcup import config as config_lib
from mjx_ballcup import env as env_lib
from mjx_ballcup import physics as physics_lib
from mjx_ballcup.types import ArmKinematics, EffectorTarget

ACTIONS = ("acceleration", "target")
REWARDS = ("paper", "shaped")
MAX_BALL_SPEED = 50.0  # m/s, beyond it a rollout is diverged (as env.task_signals)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """What the step-wise environment adds to the task's configuration (static: a change recompiles)."""

    noise_scale: float | None = None  # the ball's start noise, x the paper's stds; None: cfg.phase_b.noise_scale
    action: str = "acceleration"  # one of ACTIONS
    reward: str = "paper"  # one of REWARDS
    # m/s^2 at |action| = 1 (acceleration actions): about twice the largest the learned coupling commands (19 m/s^2
    # on 8 starts at 4x the paper's noise)
    accel_scale: float = 40.0
    shaping_weight: float = 0.5  # the shaped reward's pull towards the rim's centre (per step, x 1/horizon)
    shaping_width: float = 0.2  # m, its width
    inside_weight: float = 1.0  # the shaped reward for the ball inside the cup (per step, x 1/horizon)
    saturation_weight: float = 1.0  # the shaped reward's cost of a step with a joint torque at its limit (x 1/horizon)

    def __post_init__(self):
        if self.action not in ACTIONS:
            raise ValueError(f"action must be one of {ACTIONS}, got {self.action!r}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {self.reward!r}")
        if self.noise_scale is not None and not self.noise_scale >= 0:
            raise ValueError(f"noise_scale must be >= 0, got {self.noise_scale}")
        for name in ("accel_scale", "shaping_width"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("shaping_weight", "inside_weight", "saturation_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


class EnvState(NamedTuple):
    """Everything of an episode that a reset replaces (Brax's ``pipeline_state``): one instance."""

    data: Any  # the physics backend's state at the current control step, kinematics computed
    kin: ArmKinematics  # what the law reads there
    ball: jax.Array  # (2, 3) the ball's position and velocity as the policy sees them
    tracker: Any  # perception.TrackerState (inner None), or () where the task is not perceived
    camera: Any  # perception.Camera of the episode, or ()
    model: Any  # uncertainty.ModelDraw of the episode where the task's model is uncertain, or ()
    ref: jax.Array  # (2, 3) the acceleration reference's position and velocity
    local: jax.Array  # (3,) the ball in the cup's frame (the task's reward and success read it)
    step: jax.Array  # () int32, steps taken
    total: jax.Array  # () float32, reward given so far
    paper: jax.Array  # () float32, the paper's reward so far (the task's return at the end)
    saturated: jax.Array  # () int32, steps with a joint torque at its limit


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """Brax's ``State`` (its wrappers run on it unchanged); ``data`` is the physics state, as Playground names it."""

    pipeline_state: EnvState
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict

    def replace(self, **changes) -> State:
        return dataclasses.replace(self, **changes)

    @property
    def data(self):
        return self.pipeline_state.data


class Env(NamedTuple):
    """The environment: pure ``reset(key) -> State`` and ``step(State, action) -> State`` for one instance (vmap for a
    batch), and its sizes."""

    reset: Any
    step: Any
    observation_size: int
    action_size: int
    episode_length: int  # steps of an episode (cfg.rollout.horizon)
    config: EnvConfig
    task: env_lib.BallCup


def observation_fields(config: EnvConfig) -> tuple[str, ...]:
    """The name of each entry of the observation vector, in order."""
    names = ["time"] + [f"{g}_{a}" for g in ("cup_pos", "cup_vel", "ball_rel", "ball_rel_vel") for a in "xyz"]
    if config.action == "acceleration":
        names += [f"{g}_{a}" for g in ("ref_pos", "ref_vel") for a in "xyz"]
    return tuple(names + [f"q{i}" for i in range(env_lib.NUM_ARM_DOFS)]
                 + [f"qd{i}" for i in range(env_lib.NUM_ARM_DOFS)])


def make_env(cfg: config_lib.Config | None = None, env_config: EnvConfig | None = None, **overrides) -> Env:
    """The step-wise environment of ``cfg``'s task (default: :func:`mjx_ballcup.default_config`): its model, physics
    backend, reward sharpness, perception and control rate; ``env_config`` (or keyword overrides of its fields, e.g.
    ``action="target"``) what :class:`EnvConfig` adds."""
    cfg = config_lib.default_config() if cfg is None else cfg
    if not isinstance(cfg, config_lib.Config):
        raise TypeError(f"make_env takes a mjx_ballcup Config (mb.default_config()), got {type(cfg).__name__}")
    ec = dataclasses.replace(EnvConfig() if env_config is None else env_config, **overrides)
    task = build.load_env(cfg)
    horizon, dt = cfg.rollout.horizon, cfg.rollout.control_dt
    phys = physics_lib.make(cfg.task.backend, task, dt)
    arm = task.arm
    home = jnp.asarray(task.cup_home_pos)
    geom = task.geometry
    perceived, uncertain = cfg.task.perceived, cfg.task.uncertain
    if ec.noise_scale is None and isinstance(cfg.phase_b.noise_scale, tuple):
        raise ValueError(f"phase_b.noise_scale is a range {list(cfg.phase_b.noise_scale)}: the step-wise environment "
                         "draws its starts at one scale; give its noise_scale")
    params = env_lib.noise(cfg.phase_b.noise_scale if ec.noise_scale is None else ec.noise_scale, cfg.task.alpha,
                           cfg.perception_params(), cfg.model_params())
    action_size = 3 if ec.action == "acceleration" else 9
    obs_size = len(observation_fields(ec))
    inv_t = 1.0 / horizon

    def true_ball(d):
        return d.site_xpos[task.ball_site], d.qvel[task.ball_dof:task.ball_dof + 3]

    def observe(ps: EnvState) -> jax.Array:
        kin = ps.kin
        parts = [jnp.reshape(ps.step.astype(jnp.float32) * inv_t, (1,)), kin.pos - home, kin.vel,
                 ps.ball[0] - kin.pos, ps.ball[1] - kin.vel]
        if ec.action == "acceleration":
            parts += [ps.ref[0] - home, ps.ref[1]]
        obs = jnp.concatenate(parts + [kin.q - arm.home_q, kin.qd]).astype(jnp.float32)
        return jnp.where(jnp.all(jnp.isfinite(obs)), obs, 0.0)

    def physics_of(model):
        return phys.with_model(model) if uncertain else phys

    def row(d, tracker, camera, model):
        """The control step's state: kinematics, what the policy sees of the ball, the ball in the cup's frame."""
        ph = physics_of(model)
        dk = ph.prepare(d)
        kin = ph.kinematics(dk)
        pos, vel = true_ball(dk)
        if perceived:
            tracker, pos_seen, vel_seen = perception.sense(tracker, pos, camera.perception, camera.key, dt)
        else:
            pos_seen, vel_seen = pos, vel
        local = env_lib.ball_in_cup_frame(kin.pos, kin.rot, pos)
        return dk, kin, jnp.stack([pos_seen, vel_seen]), tracker, local

    def reset(key: jax.Array) -> State:
        if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):  # a raw uint32 key, as Brax passes
            key = jax.random.wrap_key_data(key)
        start = build.start(task, key, params, perceived, uncertain)
        data0, camera, model = start if perceived or uncertain else (start, (), ())
        ph = physics_of(model)
        d = data0 if ph.init is None else ph.init(data0)
        tracker = ()
        if perceived:
            dk = ph.prepare(d)
            tracker = perception.start(camera, *true_ball(dk), dt)
        dk, kin, ball, tracker, local = row(d, tracker, camera, model)
        ps = EnvState(data=dk, kin=kin, ball=ball, tracker=tracker, camera=camera, model=model,
                      ref=jnp.stack([kin.pos, jnp.zeros(3, jnp.float32)]), local=local, step=jnp.int32(0),
                      total=jnp.float32(0.0), paper=jnp.float32(0.0), saturated=jnp.int32(0))
        zero = jnp.float32(0.0)
        return State(pipeline_state=ps, obs=observe(ps), reward=zero, done=zero,
                     metrics={"success": zero, "return": zero, "diverged": zero},
                     info={"rng": jax.random.key_data(jax.random.fold_in(key, 1))})

    def target_of(ps: EnvState, action):
        if ec.action == "acceleration":
            acc = ec.accel_scale * jnp.clip(action, -1.0, 1.0)
            x, xd = ps.ref
            xd_next = xd + dt * acc
            return EffectorTarget(x, xd, acc), jnp.stack([x + dt * xd_next, xd_next])
        return EffectorTarget(home + action[:3], action[3:6], action[6:9]), ps.ref

    def cup_radius(model):  # the episode's drawn radius, or the model's
        return geom.cup_inner_radius if not uncertain or model.cup_radius is None else model.cup_radius

    def inside(local, radius):
        return (local[2] > 0) & (local[2] < geom.cup_depth) & (jnp.linalg.norm(local[:2]) < radius)

    def step(state: State, action: jax.Array) -> State:
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (action_size,):
            raise ValueError(f"an action of this environment has shape ({action_size},) ({ec.action!r} actions), "
                             f"got {action.shape}")
        ps = state.pipeline_state
        target, ref = target_of(ps, action)
        tau = osc.osc_torque(arm, ps.kin, target)
        d = physics_of(ps.model).advance(ps.data, ps.data, tau)
        dk, kin, ball, tracker, local = row(d, ps.tracker, ps.camera, ps.model)
        k = ps.step + 1
        last = k >= horizon
        # what the task judges at the state this step started from: its target's reach, its torque's saturation
        reach = jnp.linalg.norm(jnp.nan_to_num(target.pos, nan=jnp.inf) - task.shoulder)
        at_limit = jnp.any(jnp.abs(jnp.nan_to_num(tau)) >= 0.999 * task.torque_limit)
        saturated = ps.saturated + at_limit.astype(jnp.int32)
        absurd = (reach > env_lib.MAX_TARGET_DISTANCE) | (last & (saturated > env_lib.MAX_SATURATED_SHARE * horizon))
        # the state it leads to (not judged after the last step: the task's last state is the one before)
        pos, vel = true_ball(dk)
        finite = (jnp.all(jnp.isfinite(kin.pos)) & jnp.all(jnp.isfinite(kin.rot)) & jnp.all(jnp.isfinite(pos))
                  & jnp.all(jnp.isfinite(vel)))
        local_z = jnp.nan_to_num(local)
        height, height_before = local_z[2] - geom.cup_depth, ps.local[2] - geom.cup_depth
        radial, radius = jnp.linalg.norm(local_z[:2]), cup_radius(ps.model)
        in_wall = ((radial > radius) & (radial < radius + geom.cup_wall_thickness)
                   & (local_z[2] > 0) & (height < 0))
        broken = ~last & (~finite | in_wall | (jnp.linalg.norm(jnp.nan_to_num(vel)) > MAX_BALL_SPEED))
        diverged = absurd | broken
        crossed = ~last & (height_before > 0) & (height <= 0)
        dist2 = jnp.sum((jnp.nan_to_num(kin.pos[:2]) - jnp.nan_to_num(pos[:2])) ** 2)
        gain = paper = jnp.where(crossed, jnp.exp(-params.alpha * dist2), 0.0) * inv_t
        if ec.reward == "shaped":
            rim = jnp.nan_to_num(kin.pos + geom.cup_depth * kin.rot[:, 2])
            near = jnp.exp(-jnp.sum((jnp.nan_to_num(pos) - rim) ** 2) / (2 * ec.shaping_width**2))
            gain = gain + (jnp.where(last, 0.0, ec.shaping_weight * near + ec.inside_weight * inside(local_z, radius))
                           - ec.saturation_weight * at_limit) * inv_t
        reward = jnp.where(diverged, -ps.total, gain).astype(jnp.float32)
        done = diverged | last
        success = last & ~diverged & inside(ps.local, radius)
        ret = jnp.where(last & ~diverged, ps.paper, 0.0)  # (no crossing counts at the last step)
        new = EnvState(data=dk, kin=kin, ball=ball, tracker=tracker, camera=ps.camera, model=ps.model, ref=ref,
                       local=local_z, step=k, total=(ps.total + reward).astype(jnp.float32),
                       paper=(ps.paper + paper).astype(jnp.float32), saturated=saturated)
        f32 = lambda b: b.astype(jnp.float32)  # noqa: E731
        return state.replace(pipeline_state=new, obs=observe(new), reward=reward, done=f32(done),
                             metrics={**state.metrics, "success": f32(success), "return": f32(ret),
                                      "diverged": f32(diverged)})  # (a wrapper's own metrics stay)

    return Env(reset=reset, step=step, observation_size=obs_size, action_size=action_size, episode_length=horizon,
               config=ec, task=task)

