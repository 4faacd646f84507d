"""The small interfaces the package is built from, each a NamedTuple of pure functions (as in optax).

* :class:`Policy`    ``init_fn(params, obs) -> policy_state``, ``step_fn(policy_state, obs, params) ->
  (policy_state, EffectorTarget)``: what the arm's end effector should do next.
* :class:`Physics`   a simulator behind the rollout engine: ``prepare`` (kinematics and dynamics of the
  current state), ``kinematics`` (what the control law reads), ``advance`` (finish the step with the torques
  and hold them for the remaining substeps), ``init`` (the task's start state, an MJX data, into the backend's
  own). MJX (:mod:`mjx_ballcup.physics.mjx`) and C MuJoCo (:mod:`mjx_ballcup.physics.c`) are two.
* :class:`Task`      what the rollout engine records and shows the policy: ``observe(data, kin) -> obs`` and
  ``record(obs, kin, target, torque, data) -> record``, plus the :class:`Arm` the control law drives.
* :class:`Strategy`  a policy-search method in evosax's shape (:mod:`mjx_ballcup.strategies`).

The rollout engine (:mod:`mjx_ballcup.rollout`) knows only these; the Ball-in-a-Cup task
(:mod:`mjx_ballcup.env`), the coupled primitive (:mod:`mjx_ballcup.coupling`), MJX and the strategies
implement them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

PyTree = Any


class EffectorTarget(NamedTuple):
    """Desired end-effector (cup frame origin) position, velocity and acceleration, world frame."""

    pos: jax.Array  # (3,)
    vel: jax.Array  # (3,)
    acc: jax.Array  # (3,)


class Arm(NamedTuple):
    """What the operational-space law needs to know of the arm, besides its state (constants)."""

    home_q: jax.Array  # (n,) posture the null-space task pulls towards
    home_rot: jax.Array  # (3, 3) end-effector orientation held by the orientation task
    torque_limit: jax.Array  # (n,) symmetric actuator limits, N m


class ArmKinematics(NamedTuple):
    """The end effector's kinematics and the arm's dynamics at one state (from the physics backend)."""

    pos: jax.Array  # (3,) effector site position
    rot: jax.Array  # (3, 3) effector site orientation
    vel: jax.Array  # (3,) linear velocity of the site
    omega: jax.Array  # (3,) angular velocity
    jac: jax.Array  # (6, n) [translation; rotation] Jacobian w.r.t. the arm's joints
    jdot_qdot: jax.Array  # (6,) Jdot qdot
    mass: jax.Array  # (n, n) arm joint-space inertia
    bias: jax.Array  # (n,) bias forces minus passive forces on the arm's joints
    q: jax.Array  # (n,) arm joint positions
    qd: jax.Array  # (n,) arm joint velocities


class Policy(NamedTuple):
    """A policy as two pure functions; ``params`` is any pytree (traced)."""

    init_fn: Callable[[PyTree, PyTree], PyTree]
    step_fn: Callable[[PyTree, PyTree, PyTree], tuple[PyTree, EffectorTarget]]


class Physics(NamedTuple):
    """A physics backend for one instance (vmap batches it). ``data`` is the backend's state pytree."""

    prepare: Callable[[PyTree], PyTree]  # data -> data with kinematics and dynamics computed
    kinematics: Callable[[PyTree], ArmKinematics]  # prepared data -> what the control law reads
    advance: Callable[[PyTree, PyTree, jax.Array], PyTree]  # (data, prepared data, torques) -> next control step
    substeps: int  # physics steps per control step
    timestep: float  # s, one physics step
    init: Callable[[PyTree], PyTree] | None = None  # the task's start state (MJX data) -> the backend's data; None: as is
    # one rollout's drawn model (mjx_ballcup.uncertainty.ModelDraw) -> this backend stepping it; None: not supported
    with_model: Callable[[PyTree], Physics] | None = None


class Task(NamedTuple):
    """What the rollout engine needs of a task."""

    arm: Arm
    observe: Callable[[PyTree, ArmKinematics], PyTree]  # (prepared data, kin) -> observation for the policy
    record: Callable[[PyTree, ArmKinematics, EffectorTarget, jax.Array, PyTree], PyTree]  # one row of the trajectory


class Evaluation(NamedTuple):
    """What a strategy is told about its samples: returns in log space, and per-step log-rewards."""

    log_ret: jax.Array  # (S,) log of each sample's return (mean over its starts); -inf for zero
    log_rewards: jax.Array  # (S, P, T) log(r_t / T) per start and step (-inf where r_t = 0)


class Strategy(NamedTuple):
    """A policy-search method over a flat parameter vector (evosax's ``init / ask / tell``).

    ``params`` are the traced numbers (a sweep over them is a vmap), ``state`` a pytree; sizes (dimension,
    samples per iteration) are fixed when the strategy is made. ``ask`` returns (samples (S, D), state);
    ``tell(state, samples, evaluation, params)`` returns (state, metrics NamedTuple of scalars);
    ``mean(state)`` is the current best guess (D,) that the iteration evaluates as "the mean policy".
    """

    name: str
    num_dims: int
    num_samples: int
    default_params: Callable[[], PyTree]
    init: Callable[[jax.Array, jax.Array, PyTree], PyTree]  # (key, theta0 (D,), params) -> state
    ask: Callable[[jax.Array, PyTree, PyTree], tuple[jax.Array, PyTree]]
    tell: Callable[[PyTree, jax.Array, Evaluation, PyTree], tuple[PyTree, NamedTuple]]
    mean: Callable[[PyTree], jax.Array]
    metrics_fields: tuple[str, ...]  # names of tell's metrics, for metric files
