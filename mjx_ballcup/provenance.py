"""Where and with what a result was made: the ``meta.json`` of a run folder (package version, git commit, jax /
mujoco / mjx versions, XLA flags, devices, date, command line) and, for a multi-stage study folder, the list of its
invocations.
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys

import jax

from mjx_ballcup import runfolder


def _git_commit() -> str | None:
    """The commit of the package's own checkout (+dirty with uncommitted changes to tracked files), or None: an
    installed package (its folder is not the top of a git checkout holding this project) records none, whatever
    repository it sits in. Read-only: rev-parse, and status without optional locks (no index lock written)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, GIT_OPTIONAL_LOCKS="0")
    git = lambda *a: subprocess.run(["git", "-C", root, *a], capture_output=True, text=True, timeout=10, env=env)  # noqa: E731
    try:
        with open(os.path.join(root, "pyproject.toml")) as f:
            if 'name = "mjx_ballcup"' not in f.read():
                return None
        top = git("rev-parse", "--show-toplevel")
        if top.returncode != 0 or os.path.realpath(top.stdout.strip()) != os.path.realpath(root):
            return None
        out = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")



def _cpu_model() -> str:
    """The CPU's model name (platform.processor() is empty on Linux)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()



def cpu_features() -> str:
    """The widest vector instructions of the CPU that XLA compiles for ("avx512", "avx2", "sse", or the machine
    elsewhere): float32 results can differ between CPUs that differ in it (the host's programs round differently)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        flags = []
    for tag, flag in (("avx512", "avx512f"), ("avx2", "avx2"), ("sse", "sse2")):
        if flag in flags:
            return tag
    return platform.machine()

def meta(command: list[str] | None = None) -> dict:
    """Where and with what a result was made."""
    import mujoco

    import mjx_ballcup
    from mjx_ballcup.physics import c as c_physics
    from mjx_ballcup.physics import mjx as mjx_physics

    try:
        from importlib.metadata import version

        mjx_version = version("mujoco-mjx")
    except Exception:  # noqa: BLE001
        mjx_version = getattr(mjx_physics.mjx, "__version__", None)
    return dict(package="mjx_ballcup", version=mjx_ballcup.__version__, git_commit=_git_commit(),
                jax=jax.__version__, mujoco=mujoco.__version__, mujoco_mjx=mjx_version,
                python=platform.python_version(), machine=platform.machine(), processor=_cpu_model(),
                cpu_features=cpu_features(),
                cpu_count=os.cpu_count(), devices=[str(d) for d in jax.devices()],
                process=dict(index=jax.process_index(), count=jax.process_count()),
                xla_flags=os.environ.get("XLA_FLAGS", ""), c_engine=c_physics.engine(),
                date=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                command=list(sys.argv if command is None else command))



def write_meta(folder: str, command: list[str] | None = None, **extra) -> dict:
    os.makedirs(folder, exist_ok=True)
    m = meta(command) | extra
    runfolder.write_json(os.path.join(folder, "meta.json"), m)
    return m



def record_invocation(out: str, stages, *, physics: str | None = None, command: list[str] | None = None,
                      damaged=None, **extra) -> None:
    """``out/meta.json`` of a multi-stage experiment folder: the machine and versions of :func:`meta`, ``extra``, and
    every invocation so far in order (date, commit, the CPU's model and vector features, command (default:
    sys.argv), stages: a study resumed on another host mixes rows whose float32 rounding differs, and the top-level
    machine fields are only the last invocation's). ``physics`` (a resolved
    backend) is recorded, and a folder whose results were computed on another physics is refused
    (:class:`mjx_ballcup.runfolder.RunFolderError` naming both); ``damaged``: as :func:`runfolder.read_json`'s."""
    before = runfolder.read_json(os.path.join(out, "meta.json"), {}, damaged=damaged) or {}
    if physics is not None:
        if before.get("physics") not in (None, physics):
            raise runfolder.RunFolderError(
                f"{out} holds results on the {before['physics']!r} physics and this run's is "
                f"{physics!r}: name another --out, or --backend {before['physics']}")
        extra["physics"] = physics
    history = before.get("invocations", [])
    m = meta(command)
    history.append(dict(date=m["date"], git_commit=m["git_commit"], processor=m["processor"],
                        cpu_features=m["cpu_features"], command=m["command"], stages=list(stages)))
    write_meta(out, command, invocations=history, **extra)

