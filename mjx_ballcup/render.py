"""Offscreen rendering of a rollout with C MuJoCo (OSMesa or EGL), written as an animated GIF and a strip.

MuJoCo picks its OpenGL platform from ``MUJOCO_GL`` when it is first imported, so a process that has
already imported mujoco cannot switch: :func:`find_backend` probes each platform in a fresh subprocess
and the caller sets ``MUJOCO_GL`` before importing anything else (experiments/render_video.py does).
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
            draw.text((k * w + 6, 6), str(labels[i]), fill=(0, 0, 0))
    img.save(path)
