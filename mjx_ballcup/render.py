"""Offscreen rendering of a rollout with C MuJoCo (OSMesa or EGL), written as an animated GIF and a strip.

MuJoCo picks its OpenGL platform from ``MUJOCO_GL`` when it is first imported, so a process that has
already imported mujoco cannot switch: :func:`find_backend` probes each platform in a fresh subprocess
and :func:`video` sets ``MUJOCO_GL`` before mujoco is imported (``mjx-ballcup video`` calls it first thing).
Frames come from replaying recorded ``qpos`` (:class:`mjx_ballcup.rollout.RolloutConfig`
``record_qpos``) through ``mj_forward``: the picture is the MJX rollout's state, not a re-simulation.
"""

from __future__ import annotations

import os
import subprocess
import sys

BACKENDS = ("egl", "osmesa")  # tried in this order; MJX_BALLCUP_GL_BACKENDS="osmesa egl" overrides it

_PROBE = (
    'import mujoco; m = mujoco.MjModel.from_xml_string(\'<mujoco><worldbody><geom size=".1"/></worldbody>'
    "</mujoco>'); r = mujoco.Renderer(m, 8, 8); d = mujoco.MjData(m); mujoco.mj_forward(m, d); "
    "r.update_scene(d); r.render()"
)


def find_backend(candidates=None, timeout: float = 60.0) -> str | None:
    """The first OpenGL platform (``MUJOCO_GL`` value) that renders in a subprocess, or None."""
    wanted = os.environ.get("MUJOCO_GL")
    default = os.environ.get("MJX_BALLCUP_GL_BACKENDS", "").split() or list(BACKENDS)
    order = list(candidates) if candidates is not None else ([wanted] if wanted else []) + default
    for gl in dict.fromkeys(order):
        try:
            res = subprocess.run(
                [sys.executable, "-c", _PROBE], env=dict(os.environ, MUJOCO_GL=gl), capture_output=True, timeout=timeout
            )
        except (OSError, subprocess.TimeoutExpired):
            continue
        if res.returncode == 0:
            return gl
    return None


def render_qpos(
    mj_model,
    qpos,
    *,
    width: int = 480,
    height: int = 360,
    lookat=(0.3, 0.0, 1.15),
    distance: float = 1.0,
    azimuth: float = 140.0,
    elevation: float = -8.0,
):
    """Frames (F, H, W, 3) uint8 of the model at each row of ``qpos`` (F, nq). Needs MUJOCO_GL set."""
    import mujoco
    import numpy as np

    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != mj_model.nq:
        raise ValueError(f"qpos must have shape (frames, {mj_model.nq}), got {qpos.shape}")
    if not np.all(np.isfinite(qpos)):
        raise ValueError("qpos contains NaN or inf: the rollout diverged, nothing to render")
    d = mujoco.MjData(mj_model)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    frames = []
    with mujoco.Renderer(mj_model, height, width) as renderer:
        for q in qpos:
            d.qpos[:] = q
            mujoco.mj_forward(mj_model, d)
            renderer.update_scene(d, camera=cam)
            frames.append(renderer.render().copy())
    return np.stack(frames)


def write_gif(frames, path: str, fps: float) -> None:
    """An animated GIF (Pillow, which matplotlib already needs)."""
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0)


def write_strip(frames, path: str, count: int = 8, labels=None) -> None:
    """``count`` evenly spaced frames side by side as one PNG (labels: text per chosen frame)."""
    import numpy as np
    from PIL import Image, ImageDraw

    idx = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    strip = np.concatenate([frames[i] for i in idx], axis=1)
    img = Image.fromarray(strip)
    if labels is not None:
        draw = ImageDraw.Draw(img)
        w = frames.shape[2]
        for k, i in enumerate(idx):
            draw.text((k * w + 6, 6), str(labels[i]), fill=(255, 255, 255), stroke_width=2, stroke_fill=(0, 0, 0))
    img.save(path)


def video(policy: str, out: str, *, name: str = "catch", which: str = "learned", noise_scale: float = 1.0,
          seed: int | None = None, start_index: int = 0, horizon: int = 200, every: int = 2, width: int = 480,
          height: int = 360, gl: str = "auto", physics: str = "auto", log=print) -> dict:
    """``policy`` (a file or a shipped name) catching the ball from start ``start_index`` of ``seed`` (default: the
    test seed) at ``noise_scale``, its coupling ``which`` (:data:`mjx_ballcup.config.COUPLINGS`): the rollout on
    ``physics``, its states replayed through C MuJoCo's offscreen renderer into ``out/NAME.gif``,
    ``NAME_strip.png`` (8 frames, their times in white on black) and ``NAME.json`` (start, outcome, physics).
    Where no OpenGL platform renders (``gl``: auto, egl or osmesa), ``NAME_skipped.txt`` says so and the record
    has ``skipped``; nothing else fails. Call before anything imports mujoco."""
    os.makedirs(out, exist_ok=True)
    backend = find_backend(None if gl == "auto" else [gl])
    if backend is None:
        tried = [gl] if gl != "auto" else (([os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else [])
                                           + (os.environ.get("MJX_BALLCUP_GL_BACKENDS", "").split() or list(BACKENDS)))
        msg = (f"no OpenGL platform for offscreen rendering (tried MUJOCO_GL={', '.join(tried)}); install EGL or "
               "OSMesa (e.g. libegl1 / libosmesa6) to get the video. Skipped.")
        log(msg)
        with open(os.path.join(out, f"{name}_skipped.txt"), "w") as f:
            f.write(msg + "\n")
        return dict(skipped=msg)
    if "mujoco" in sys.modules and os.environ.get("MUJOCO_GL") != backend:
        raise RuntimeError(f"mujoco was imported before the video chose its OpenGL platform ({backend}): set "
                           f"MUJOCO_GL={backend} before importing it")
    os.environ["MUJOCO_GL"] = backend
    import jax
    import numpy as np

    from mjx_ballcup import build, coupling, policyfile, runfolder, seeds
    from mjx_ballcup import env as env_lib
    from mjx_ballcup import physics as physics_lib
    from mjx_ballcup import rollout as rollout_lib

    path = policyfile.resolve(policy)
    coupled, params, _ = policyfile.load_policy(path)
    env = env_lib.load()
    params = coupling.PolicyParams(build.coupling_variant(coupled, params.primitive, params.weights, which),
                                   params.primitive)
    seed = seeds.TEST_SEED if seed is None else int(seed)
    key = jax.random.split(jax.random.key(seed), start_index + 1)[start_index]
    data0 = env_lib.reset(key, env, env_lib.noise(noise_scale))
    rcfg = rollout_lib.RolloutConfig(control_dt=coupled.control_dt, horizon=horizon)
    resolved = physics_lib.resolve(physics)
    traj, _ = build.single_rollout(env, coupled, rcfg, resolved)(params, data0)
    sig = env_lib.signals(env, traj)
    frames = render_qpos(env.mj_model, np.asarray(traj.qpos)[::every], width=width, height=height)
    fps = 1.0 / (coupled.control_dt * every)
    write_gif(frames, os.path.join(out, f"{name}.gif"), fps)
    times = [f"t={t:.2f}s" for t in np.asarray(traj.time)[::every]]
    write_strip(frames, os.path.join(out, f"{name}_strip.png"), count=8, labels=times)
    info = dict(policy=os.path.relpath(os.path.abspath(path), os.path.abspath(out)), coupling=which,
                noise_scale=float(noise_scale), seed=seed, start_index=int(start_index),
                ball_in_cup=bool(sig.success), physics=resolved, backend=backend, frames=len(frames), fps=fps)
    runfolder.write_json(os.path.join(out, f"{name}.json"), info)
    log(f"wrote {name}.gif ({len(frames)} frames, {fps:g} fps, {backend}) and {name}_strip.png; "
        f"ball in cup: {info['ball_in_cup']}")
    return info
