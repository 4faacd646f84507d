"""An uncertain model: the string's length, the ball's mass, the cup's inner radius, the arm's joint damping and dry
friction and torque noise drawn per rollout, the same draws under either physics backend.

Every std at 0 (the default) is the nominal model, and no part of this is compiled at all (the programs are those
of a task without it). Otherwise each rollout draws its own model from its start's key (:func:`draw`, folded with
its own tag, so the start and the camera's draws stay what they were):

- the string's length ``L + std * z`` (m);
- the ball's mass ``m (1 + std * z)`` (its inertia scaled with it: a uniform sphere of the same radius);
- each arm joint's damping ``b_j (1 + std * z_j)``, independently per joint;
- each arm joint's dry friction (MuJoCo's ``frictionloss``, nominally none): ``std * limit_j * |z_j|`` (N m, a
  share of the joint's torque limit ``limit_j``; the magnitude of a normal, as a friction is never negative);
- the cup's inner radius ``r + std * z`` (m): its walls (the geoms named ``cup_wall*``) move radially, each keeping
  its size, so the wall's centre line goes from ``r + t / 2`` to the drawn radius plus ``t / 2`` (``t`` the wall's
  thickness); the cup body's inertia follows (its mass and centre of mass do not move: the walls are symmetric about
  its axis), and the success test reads the drawn radius (the trajectory carries it, ``Trajectory.cup_radius``);
- torque noise: at every control step, each joint's commanded torque plus ``std * limit_j * z`` (``limit_j`` the
  joint's torque limit, so one std is a share of each joint's range), held over the control step's physics steps
  with the torque; MuJoCo then clips to the limits as it does the commanded torque.

Each ``z`` is a standard normal truncated at +-3 (no negative length, mass or damping at the stds a config accepts).

Who knows what: the physics steps the drawn model; the controller keeps the nominal one. The operational-space
law reads the arm's inertia and bias forces from the simulator, which for the arm's joints depend on the drawn
model only through the damping and the cup's inertia (the ball hangs from a string, outside the arm's tree): the
passive term is put back to the nominal damping's, and the cup's drawn rotational inertia is replaced by the
nominal one in the joint-space inertia and the bias (its Euler terms through the cup's rotational Jacobian:
:func:`nominal_law`). The start places the ball at the drawn string's rest length
(the nominal rest length plus the drawn change of ``L``; the sag of the string's soft limit under a 5 % heavier
ball changes it by micrometres and is not redrawn).

Where the model reaches the backends: MJX runs each rollout on its own copy of the model's fields under ``vmap``
(:func:`mjx_model`); C MuJoCo gets the numbers per instance (:func:`values`) and writes them into that instance's
own copy of the model (the native engine, :mod:`mjx_ballcup.physics.c`). Both write the constants MuJoCo's
``mj_setConst`` derives from the ball's mass (which MJX cannot run under jit): the subtree masses (C MuJoCo's
com-based dynamics read them: without them a 30 % heavier ball moved 0.15 m off its path in 1 s, measured), the
ball's ``invweight0`` and ``dof_M0`` (scaled with its mass) and the string's ``invweight0`` (the arm's share plus
the ball's, which scales with one over its mass; the constraint's softness follows it). The string's length and
the damping enter no constant. A drawn cup radius writes the cup body's inertia, and not the arm's constants that
``mj_setConst`` derives from it (its joints' ``invweight0`` and ``dof_M0``, which set the softness of joint-limit
and friction rows): at the largest draw (3 stds of 2 mm) they move by at most 0.5 %, the string's invweight0 by
0.004 % (measured; tests/test_uncertainty.py holds them to it).

The torque noise and the friction are static switches where the others are not: unset (None) neither is compiled
(no draw per control step; no friction rows in MJX's solver, which sizes them from its model's static mask of
joints with friction, set for the arm's joints where the friction is drawn). So is the cup's radius: unset, no wall
moves and nothing of it is compiled.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

SETTINGS = ("string_length_std", "ball_mass_std", "damping_std", "torque_noise", "friction_std",
            "cup_radius_std")  # the task config's
# the largest std each accepts; the cup's radius at 3 stds of 2 mm still closes its walls (adjacent walls overlap)
LIMITS = dict(string_length_std=0.02, ball_mass_std=0.3, damping_std=0.3, torque_noise=0.2, friction_std=0.05,
              cup_radius_std=0.002)
TRUNCATION = 3.0  # each draw's standard normal is truncated at +-TRUNCATION
_TAG = 0x6D6F646C  # "modl": the model key of a rollout, folded into the key of its start
_TORQUE_TAG = 0x74617571  # "tauq": its torque noise's key
_FRICTION_TAG = 0x66726963  # "fric": its joints' friction's key
_CUP_TAG = 0x63757072  # "cupr": its cup radius's key


class ModelParams(NamedTuple):
    """Traced stds of the uncertain model (a change never recompiles; ``torque``, ``friction`` and ``cup_radius``
    None, their default, compile no torque noise, friction or moved walls at all, where a number, 0 too, draws
    them)."""

    string_length: jax.Array | float = 0.0  # () m
    ball_mass: jax.Array | float = 0.0  # () relative
    damping: jax.Array | float = 0.0  # () relative, per arm joint
    torque: jax.Array | float | None = None  # () share of each joint's torque limit, per control step
    friction: jax.Array | float | None = None  # () share of each joint's torque limit
    cup_radius: jax.Array | float | None = None  # () m


class Nominal(NamedTuple):
    """The nominal model's numbers the draws scale (read once from the task, :func:`nominal`)."""

    string_length: float
    ball_mass: float
    damping: np.ndarray  # (n,) the arm's joints
    torque_limit: np.ndarray  # (n,)
    start_time: float  # s, the simulated time of the task's start (its step 0)
    string_invweight: tuple[float, float]  # the string's invweight0: the arm's share, the ball's share at its mass
    cup_radius: float  # m, the cup's inner radius
    cup_wall_centre: float  # m, its walls' centre line: the inner radius plus half the wall's thickness
    cup_walls: tuple[int, ...]  # the walls' geom ids
    cup_inertia: np.ndarray  # (3,) the cup body's principal inertia
    cup_inertia_change: np.ndarray | str  # (3,) its change per unit of (scale^2 - 1); a str: why it cannot be drawn
    cup_frame: np.ndarray  # (3, 3) the cup's principal axes in the frame of the effector site (columns)


class ModelDraw(NamedTuple):
    """One rollout's model, part of its start."""

    string_length: jax.Array  # () m
    ball_mass: jax.Array  # () kg
    damping: jax.Array  # (n,) N m s / rad, the arm's joints
    torque_std: jax.Array | None  # (n,) N m, per control step; None: no torque noise
    string_invweight: jax.Array  # () the string's invweight0 at the drawn mass (as mj_setConst computes it)
    friction: jax.Array | None  # (n,) N m, the arm's joints' dry friction; None: none
    key: jax.Array  # raw key data, uint32 (2,): the torque noise's
    cup_radius: jax.Array | None = None  # () m, the cup's inner radius; None: the model's
    cup_scale: jax.Array | None = None  # () the walls' radial positions' factor
    cup_inertia: jax.Array | None = None  # (3,) the cup body's principal inertia at that radius


def params_of(task) -> ModelParams:
    """The traced stds of a task config's (:class:`mjx_ballcup.config.TaskConfig`) uncertain model: each std not
    given at 0, the torque noise and the friction, static switches, None where not given."""
    return ModelParams(string_length=task.string_length_std or 0.0, ball_mass=task.ball_mass_std or 0.0,
                       damping=task.damping_std or 0.0, torque=task.torque_noise, friction=task.friction_std,
                       cup_radius=task.cup_radius_std)


def nominal(env) -> Nominal:
    """The task's (:class:`mjx_ballcup.env.BallCup`) nominal numbers (read once per task)."""
    if not hasattr(env, "_uncertainty_nominal"):
        env._uncertainty_nominal = _nominal(env)
    return env._uncertainty_nominal


def _nominal(env) -> Nominal:
    import copy

    import mujoco

    m, n = env.mj_model, env.num_arm_dofs
    # MuJoCo's invweight0 of the string (J M^-1 J^T at qpos0) is the arm's share plus the ball's, which scales with
    # one over the ball's mass: read from mj_setConst of the model with the ball twice as heavy
    heavy = copy.deepcopy(m)
    heavy.body_mass[env.ball_body] *= 2
    heavy.body_inertia[env.ball_body] *= 2
    mujoco.mj_setConst(heavy, mujoco.MjData(heavy))
    inv, inv2 = float(m.tendon_invweight0[env.string_tendon]), float(heavy.tendon_invweight0[env.string_tendon])
    ball = 2.0 * (inv - inv2)
    g, c = env.geometry, env.cup_body
    walls = tuple(i for i in range(m.ngeom) if m.geom(i).name.startswith("cup_wall"))
    frame = _mat(m.site_quat[env.cup_site]).T @ _mat(m.body_iquat[c])
    return Nominal(string_length=g.string_length, ball_mass=float(m.body_mass[env.ball_body]),
                   damping=np.asarray(m.dof_damping[:n], np.float32), torque_limit=np.asarray(env.torque_limit),
                   start_time=float(env.mjx_data0.time), string_invweight=(inv - ball, ball),
                   cup_radius=g.cup_inner_radius, cup_wall_centre=g.cup_inner_radius + g.cup_wall_thickness / 2,
                   cup_walls=walls, cup_inertia=np.asarray(m.body_inertia[c], np.float32),
                   cup_inertia_change=_cup_inertia_change(env, walls), cup_frame=frame.astype(np.float32))


def _mat(quat) -> np.ndarray:
    import mujoco

    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, np.float64))
    return out.reshape(3, 3)


def _cup_inertia_change(env, walls, scale: float = 1.1):
    """The cup body's principal inertia per unit of (scale^2 - 1), from MuJoCo's own compile of the model with its
    walls at ``scale`` times their radial positions (the change is exactly quadratic in the scale for walls
    symmetric about the cup's axis); a str saying why where they are not (its centre of mass or axes move)."""
    import mujoco

    m, c = env.mj_model, env.cup_body
    try:  # (what cannot be read here refuses the radius's draw alone, not the task's other draws)
        spec = mujoco.MjSpec.from_file(env.xml_path)
        for i in walls:
            geom = spec.geom(m.geom(i).name)
            geom.pos[:2] = np.asarray(geom.pos[:2]) * scale
        moved = spec.compile()
    except Exception as exc:  # noqa: BLE001
        return f"the cup's walls of {env.xml_path!r} cannot be moved and recompiled ({type(exc).__name__}: {exc})"
    r0, r1 = _mat(m.body_iquat[c]), _mat(moved.body_iquat[c])
    tensor = r0.T @ r1 @ np.diag(moved.body_inertia[c]) @ r1.T @ r0  # in the nominal principal axes
    off = np.abs(tensor - np.diag(np.diag(tensor))).max()
    if off > 1e-6 * np.abs(tensor).max() or np.abs(moved.body_ipos[c] - m.body_ipos[c]).max() > 1e-9:
        return (f"the cup's walls in {env.xml_path!r} are not symmetric about its axis (moving them moves its centre "
                "of mass or principal axes)")
    return ((np.diag(tensor) - m.body_inertia[c]) / (scale**2 - 1)).astype(np.float32)


def draw(start_key: jax.Array, params: ModelParams, nom: Nominal) -> ModelDraw:
    """The model of the rollout whose start ``start_key`` (a typed key) draws."""
    key = jax.random.fold_in(start_key, _TAG)
    kl, km, kd = jax.random.split(key, 3)
    z = lambda k, shape=(): jax.random.truncated_normal(k, -TRUNCATION, TRUNCATION, shape, jnp.float32)  # noqa: E731
    n = nom.damping.shape[0]
    scale = 1.0 + params.ball_mass * z(km)
    friction = None if params.friction is None else params.friction * jnp.asarray(nom.torque_limit) * jnp.abs(
        z(jax.random.fold_in(key, _FRICTION_TAG), (n,)))
    cup = {}
    if params.cup_radius is not None:
        if isinstance(nom.cup_inertia_change, str):
            raise ValueError(f"task.cup_radius_std: {nom.cup_inertia_change}")
        radius = nom.cup_radius + params.cup_radius * z(jax.random.fold_in(key, _CUP_TAG))
        cup_scale = (radius - nom.cup_radius + nom.cup_wall_centre) / nom.cup_wall_centre
        cup = dict(cup_radius=radius, cup_scale=cup_scale,
                   cup_inertia=jnp.asarray(nom.cup_inertia) + (cup_scale**2 - 1) * jnp.asarray(nom.cup_inertia_change))
    return ModelDraw(string_length=nom.string_length + params.string_length * z(kl), ball_mass=nom.ball_mass * scale,
                     string_invweight=nom.string_invweight[0] + nom.string_invweight[1] / scale,
                     damping=jnp.asarray(nom.damping) * (1.0 + params.damping * z(kd, (n,))),
                     torque_std=None if params.torque is None else params.torque * jnp.asarray(nom.torque_limit),
                     friction=friction, key=jax.random.key_data(jax.random.fold_in(key, _TORQUE_TAG)), **cup)


def torque_noise(model: ModelDraw, step) -> jax.Array:
    """(n,) the torque noise of control step ``step``, drawn from ``fold_in(model.key, step)``."""
    k = jax.random.fold_in(jax.random.wrap_key_data(model.key), step)
    return model.torque_std * jax.random.normal(k, model.torque_std.shape, jnp.float32)


def step_index(time, nom: Nominal, control_dt: float) -> jax.Array:
    """The control step (0 at the start) that begins at simulated ``time`` (s): the physics' own clock, read on
    either backend."""
    return jnp.round((time - nom.start_time) / control_dt).astype(jnp.int32)


def nominal_law(kin, model: ModelDraw, nom: Nominal):
    """The arm's kinematics as the controller's nominal model sees them: the simulator's bias forces minus its
    passive forces, with the drawn damping's passive term replaced by the nominal damping's; with a drawn cup
    radius, the drawn cup's rotational inertia (its centre of mass does not move) replaced by the nominal one in the
    joint-space inertia (``Jr^T dI Jr``) and the bias (``Jr^T (dI Jdot_r qd + w x dI w)``)."""
    bias = kin.bias + (jnp.asarray(nom.damping) - model.damping) * kin.qd
    if model.cup_inertia is None:
        return kin._replace(bias=bias)
    axes = kin.rot @ jnp.asarray(nom.cup_frame)  # world <- the cup's principal axes
    extra = axes @ jnp.diag(model.cup_inertia - jnp.asarray(nom.cup_inertia)) @ axes.T  # world frame
    jr = kin.jac[3:]
    return kin._replace(mass=kin.mass - jr.T @ extra @ jr,
                        bias=bias - jr.T @ (extra @ kin.jdot_qdot[3:] + jnp.cross(kin.omega, extra @ kin.omega)))


def perturbed(phys, model: ModelDraw, nom: Nominal, control_dt: float):
    """``phys`` (a :class:`mjx_ballcup.types.Physics` stepping the drawn model) under the controller's nominal law
    (:func:`nominal_law`), each control step's torques plus the draw's torque noise (where it has one)."""
    def kinematics(dk):
        return nominal_law(phys.kinematics(dk), model, nom)

    def advance(d, dk, tau):
        return phys.advance(d, dk, tau + torque_noise(model, step_index(d.time, nom, control_dt)))

    return phys._replace(kinematics=kinematics, advance=phys.advance if model.torque_std is None else advance,
                         with_model=None)


def values(model: ModelDraw) -> jax.Array:
    """(3 + n,) float32, what the C backend's native engine writes into its instance's model: the string's length,
    the ball's mass, the string's invweight0, the arm's damping; then its friction (n) where drawn, then (4) the
    walls' radial factor and the cup's principal inertia where its radius is drawn."""
    cup = [] if model.cup_scale is None else [model.cup_scale[None], model.cup_inertia]
    return jnp.concatenate([model.string_length[None], model.ball_mass[None], model.string_invweight[None],
                            model.damping] + ([] if model.friction is None else [model.friction]) + cup
                           ).astype(jnp.float32)


def mjx_model(m, model: ModelDraw, *, tendon: int, ball_body: int, cup: tuple[int, tuple[int, ...]] = (0, ())):
    """The MJX model ``m`` with one rollout's drawn fields (vmap it for a batch of draws); ``cup``: the cup's body
    and its walls' geoms (:attr:`Nominal.cup_walls`), for a drawn radius."""
    n = model.damping.shape[0]
    scale = model.ball_mass / m.body_mass[ball_body]
    chain = [ball_body]  # the ball's body and its ancestors: their subtree masses (MJX's sensors read them)
    while chain[-1] != 0:
        chain.append(int(m.body_parentid[chain[-1]]))
    dofs = np.arange(m.body_dofadr[ball_body], m.body_dofadr[ball_body] + m.body_dofnum[ball_body])
    added = model.ball_mass - m.body_mass[ball_body]
    out = m.replace(tendon_range=m.tendon_range.at[tendon, 1].set(model.string_length),
                     tendon_invweight0=m.tendon_invweight0.at[tendon].set(model.string_invweight),
                     body_mass=m.body_mass.at[ball_body].set(model.ball_mass),
                     body_subtreemass=m.body_subtreemass.at[np.asarray(chain)].add(added),
                     body_invweight0=m.body_invweight0.at[ball_body].divide(scale),
                     dof_invweight0=m.dof_invweight0.at[dofs].divide(scale),
                     dof_M0=m.dof_M0.at[dofs].multiply(scale),
                     body_inertia=m.body_inertia.at[ball_body].multiply(scale),
                     dof_damping=m.dof_damping.at[:n].set(model.damping))
    if model.cup_scale is not None:
        walls = np.asarray(cup[1])
        out = out.replace(geom_pos=out.geom_pos.at[walls, :2].multiply(model.cup_scale),
                          body_inertia=out.body_inertia.at[cup[0]].set(model.cup_inertia))
    if model.friction is None:
        return out
    mask = np.asarray(m._impl.dof_hasfrictionloss).copy()  # static: the solver's friction rows are sized from it
    mask[:n] = True
    return out.replace(dof_frictionloss=out.dof_frictionloss.at[:n].set(model.friction)).tree_replace(
        {"_impl.dof_hasfrictionloss": mask})
