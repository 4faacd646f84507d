"""What the coupling perceives of the ball: a camera with latency, position noise, a frame rate and lost frames,
followed by a tracker that estimates the ball's position and velocity from the frames it receives.

Ideal perception (every number at its default) reads the simulator's exact ball state every control step, and no
perception stage is compiled at all (the programs are those of a task without it). Otherwise the policy is wrapped
(:func:`wrap`): the task still records the true ball (the reward and success are the simulator's), and the policy
sees the tracker's estimate.

The camera (all numbers traced: one compiled program serves every latency, noise, rate and loss):

- frame ``n`` images the ball at ``t_n = n / camera_rate`` (the camera's clock starts with the controller's), its
  true position interpolated linearly between the two control steps around ``t_n``, plus Gaussian noise of std
  ``noise`` per axis;
- it reaches the controller ``latency`` seconds later: a control step at time ``t`` uses the newest frame with
  ``t_n + latency <= t``, held until the next one arrives (sample and hold); the camera is no faster than the
  control rate, so at most one new frame arrives per control step. The age of what the policy sees is so the
  latency rounded up to the frames' grid (at the control rate: any latency in (0, control_dt] is one step);
- a frame is lost with probability ``drop`` (the tracker then holds its estimate).

The tracker is an alpha-beta filter on the received frames: predicted ``p + v dt`` (``dt`` the time between the
frames it used), corrected by ``alpha`` (position) and ``beta / dt`` (velocity) times the residual. ``alpha = beta =
1`` (the default) is the plain finite difference of the last two received frames. The velocity the coupling uses
is the tracker's, never the simulator's. The tracker starts on the start state (the ball hangs still before the
swing, watched before it): position the start's image with frame 0's noise, velocity the start's velocity.

The noise and the losses of frame ``n`` are drawn from ``fold_in(key, n)`` of the rollout's perception key (derived
from the key that draws its start, :func:`camera`): the same draws under either physics backend, and
independent between the rollouts of a batch. The state is a small history of the true ball positions (enough
control steps to cover ``MAX_LATENCY`` plus one frame period at ``MIN_CAMERA_RATE``), the estimate and the frame
counter.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mjx_ballcup.types import Policy

MAX_LATENCY = 0.1  # s, the largest latency a task may set
MIN_CAMERA_RATE = 10.0  # Hz, the slowest camera
MAX_NOISE = 0.05  # m, the largest position noise (beyond it the ball is lost, not measured)
SETTINGS = ("latency", "ball_noise", "camera_rate", "frame_drop", "tracker")  # their names in the task's config
_TAG = 0x70657263  # "perc": the perception key of a rollout, folded into the key of its start


class PerceptionParams(NamedTuple):
    """Traced numbers of the perception (a change never recompiles)."""

    latency: jax.Array | float = 0.0  # () s, from a frame's sample time to its use
    noise: jax.Array | float = 0.0  # () m, std of the imaged position per axis
    frame_period: jax.Array | float = 0.01  # () s, one over the camera rate
    drop: jax.Array | float = 0.0  # () probability that a frame is lost
    alpha: jax.Array | float = 1.0  # () the tracker's position gain
    beta: jax.Array | float = 1.0  # () its velocity gain


class Camera(NamedTuple):
    """A rollout's camera, part of its start: the perception's numbers and the rollout's perception key."""

    perception: PerceptionParams
    key: jax.Array  # raw key data, uint32 (2,)


class Sensed(NamedTuple):
    """The parameters of a policy behind a camera: its own and the rollout's camera."""

    policy: object  # the wrapped policy's params
    camera: Camera


class TrackerState(NamedTuple):
    history: jax.Array  # (H, 3) true ball positions at this and the last H - 1 control steps, newest first
    pos: jax.Array  # (3,) the tracker's position estimate
    vel: jax.Array  # (3,) its velocity estimate
    frame: jax.Array  # () int32, the newest frame that has arrived (used or lost)
    frame_time: jax.Array  # () s, the sample time of the last frame the tracker used
    step: jax.Array  # () int32, control steps since the start
    inner: object  # the wrapped policy's state


def tracker_error(tracker) -> str | None:
    """What is wrong with a tracker's (alpha, beta) (None: nothing): two numbers, the alpha-beta filter's stable
    gains."""
    if len(tracker) != 2:
        return f"takes two numbers (alpha, beta), got {list(tracker)}"
    a, b = tracker
    if not (0 < a <= 1 and 0 < b <= 4 - 2 * a):
        return f"(alpha, beta) must have 0 < alpha <= 1 and 0 < beta <= 4 - 2 alpha, got {list(tracker)}"
    return None


def params_of(task, control_dt: float) -> PerceptionParams:
    """The traced numbers of a task config's (:class:`mjx_ballcup.config.TaskConfig`) perception settings, each not
    given at its ideal value (a camera at the control rate)."""
    tracker = task.tracker or (1.0, 1.0)
    return PerceptionParams(latency=task.latency or 0.0, noise=task.ball_noise or 0.0,
                            frame_period=1.0 / task.camera_rate if task.camera_rate else control_dt,
                            drop=task.frame_drop or 0.0, alpha=tracker[0], beta=tracker[1])


def history_length(control_dt: float) -> int:
    """Control steps of true positions kept: the latency plus one frame period at their limits, and one more for
    the interpolation."""
    return int(math.ceil((MAX_LATENCY + 1.0 / MIN_CAMERA_RATE) / control_dt - 1e-9)) + 2


def camera(start_key: jax.Array, params: PerceptionParams) -> Camera:
    """The camera of the rollout whose start ``start_key`` (a typed key) draws: its key folded from that one."""
    return Camera(params, jax.random.key_data(jax.random.fold_in(start_key, _TAG)))


def _frame_draws(key, n, p: PerceptionParams):
    k = jax.random.fold_in(jax.random.wrap_key_data(key), n)
    k_noise, k_drop = jax.random.split(k)
    noise = p.noise * jax.random.normal(k_noise, (3,), jnp.float32)
    lost = jax.random.uniform(k_drop, (), jnp.float32) < p.drop
    return noise, lost


def _image(history, lag_steps):
    """The true position ``lag_steps`` control steps ago (>= 0, fractional), interpolated in the history."""
    h = history.shape[0]
    j = jnp.clip(jnp.floor(lag_steps).astype(jnp.int32), 0, h - 2)
    f = jnp.clip(lag_steps - j, 0.0, 1.0)
    return (1.0 - f) * history[j] + f * history[j + 1]


def sense(state: TrackerState, ball_pos, p: PerceptionParams, key, control_dt: float):
    """The camera and the tracker at control step ``state.step`` (``ball_pos`` the true position then): (the new
    state, ``inner`` untouched; the perceived position; the perceived velocity)."""
    t = state.step.astype(jnp.float32) * control_dt
    history = jnp.concatenate([ball_pos[None], state.history[:-1]])
    # the newest frame that has arrived (the small margin keeps k * dt / dt from rounding down to k - 1)
    n = jnp.floor((t - p.latency) / p.frame_period + 1e-4).astype(jnp.int32)
    new = n > state.frame
    t_n = n.astype(jnp.float32) * p.frame_period
    noise, lost = _frame_draws(key, n, p)
    z = _image(history, (t - t_n) / control_dt) + noise
    dt = jnp.maximum(t_n - state.frame_time, 1e-6)
    pred = state.pos + state.vel * dt
    r = z - pred
    use = new & ~lost
    pos = jnp.where(use, pred + p.alpha * r, state.pos)
    vel = jnp.where(use, state.vel + p.beta / dt * r, state.vel)
    out = state._replace(history=history, pos=pos, vel=vel, frame=jnp.maximum(n, state.frame),
                         frame_time=jnp.where(use, t_n, state.frame_time), step=state.step + 1)
    return out, pos, vel


def start(camera: Camera, pos, vel, control_dt: float) -> TrackerState:
    """The tracker on the start state (``inner`` None): the start's image with frame 0's noise, its velocity; then
    :func:`sense` at every control step from the first (t = 0) on."""
    noise, _ = _frame_draws(camera.key, jnp.int32(0), camera.perception)
    return TrackerState(history=jnp.broadcast_to(pos, (history_length(control_dt), 3)), pos=pos + noise, vel=vel,
                        frame=jnp.int32(0), frame_time=jnp.float32(0.0), step=jnp.int32(0), inner=None)


def wrap(policy: Policy, control_dt: float, observe_ball, replace_ball) -> Policy:
    """``policy`` behind the camera and the tracker; its params become :class:`Sensed`.

    ``observe_ball(obs) -> (position, velocity)`` reads the true ball from the task's observation,
    ``replace_ball(obs, position, velocity)`` gives the observation the policy sees. The rollout calls ``init_fn``
    and then ``step_fn`` at every control step from the first (t = 0) on."""

    def init_fn(params: Sensed, obs):
        state = start(params.camera, *observe_ball(obs), control_dt)
        return state._replace(inner=policy.init_fn(params.policy, replace_ball(obs, state.pos, state.vel)))

    def step_fn(state: TrackerState, obs, params: Sensed):
        true_pos, _ = observe_ball(obs)
        state, pos, vel = sense(state, true_pos, params.camera.perception, params.camera.key, control_dt)
        inner, target = policy.step_fn(state.inner, replace_ball(obs, pos, vel), params.policy)
        return state._replace(inner=inner), target

    return Policy(init_fn=init_fn, step_fn=step_fn)
