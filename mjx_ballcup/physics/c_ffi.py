"""The C backend's control step as a native XLA FFI handler (``c_step.cc``), built on first use.

The handler steps a batch of C MuJoCo simulations on native threads from inside the compiled program: no Python, no
GIL and no NumPy copies per control step, where ``jax.pure_callback`` costs about 0.1 ms per call before any data
moves and a few tenths more for the batch's inputs and outputs (``benchmarks/c_breakdown.py``). It computes the same
numbers as the Python host (``mujoco.batch`` through ``jax.pure_callback``), which stays the fallback and the
reference (``tests/test_physics_c.py``).

The library is compiled with the C++ compiler (``$CXX``, else ``g++``) against jaxlib's FFI headers and the mujoco
wheel's headers and library, into ``<cache>/ffi/<hash>/`` (the hash of the source, the compiler command and the
versions), once per machine; a failed build raises :class:`BuildError` with the compiler's message.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import hashlib
import os
import shlex
import shutil
import subprocess
import tempfile
import threading

TARGET = "mjx_ballcup_c_step"
START_TARGET = "mjx_ballcup_c_start"  # a rollout's start state and its stages (no Python: the program caches)
STEP_MODEL_TARGET = "mjx_ballcup_c_step_model"  # the two above, each instance on its drawn model's numbers
START_MODEL_TARGET = "mjx_ballcup_c_start_model"
GENERIC_TARGET = "mjx_ballcup_cstep"  # any model's mj_step over its state rows (mjx_ballcup.physics.cstep)
SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "c_step.cc")
_LOCK = threading.Lock()
_REGISTERED: list = []  # the loaded library, kept alive once registered
_TEMP: dict = {}  # this process's build folder where the cache folder is not usable


class BuildError(RuntimeError):
    """The native handler could not be built or loaded."""


def mujoco_paths():
    """The mujoco package's folder, its C headers' folder and its shared library (libmujoco.so*)."""
    import mujoco

    root = os.path.dirname(mujoco.__file__)
    libs = sorted(glob.glob(os.path.join(root, "libmujoco.so*")))
    include = os.path.join(root, "include")
    if not libs or not os.path.isdir(include):
        raise BuildError(f"the mujoco package at {root} ships no libmujoco.so or include/ to build against")
    return root, include, libs[0]


def build_command(out: str) -> list[str]:
    """The compiler command that builds the handler into ``out``."""
    import jax

    root, include, lib = mujoco_paths()
    cxx = shlex.split(os.environ.get("CXX", "g++"))
    return [*cxx, "-O2", "-std=c++17", "-shared", "-fPIC", "-pthread", f"-I{jax.ffi.include_dir()}", f"-I{include}",
            SOURCE, "-o", out, f"-L{root}", f"-l:{os.path.basename(lib)}", f"-Wl,-rpath,{root}"]


def library_path() -> str:
    """The built library, compiled now if this machine has none for this source and these versions."""
    import jax
    import jaxlib
    import mujoco

    from mjx_ballcup import _xla

    with open(SOURCE, "rb") as f:
        source = f.read()
    probe = build_command("OUT")
    key = hashlib.sha256(source + " ".join(probe).encode() + f"{jax.__version__} {jaxlib.__version__} "
                         f"{mujoco.__version__}".encode()).hexdigest()[:16]
    folder = os.path.join(os.path.dirname(_xla.cache_dir()), "ffi", key)
    path = os.path.join(folder, "libmjx_ballcup_c_step.so")
    if _verified(path):
        return path
    if shutil.which(probe[0]) is None:
        raise BuildError(f"no C++ compiler {probe[0]!r} on PATH (set CXX) to build the C backend's native step")
    if _xla.unusable_cache(folder) is not None:  # a read-only home, say (configure_cache warned): this process's own
        folder = _TEMP.setdefault("folder", tempfile.mkdtemp(prefix="mjx_ballcup_ffi_"))
        path = os.path.join(folder, "libmjx_ballcup_c_step.so")
        if _verified(path):
            return path
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            tmp_out = os.path.join(tmp, "lib.so")
            res = subprocess.run(build_command(tmp_out), capture_output=True, text=True)
            if res.returncode != 0:
                raise BuildError(f"building {SOURCE} failed ({' '.join(build_command(tmp_out))}):\n"
                                 f"{res.stderr[-4000:]}")
            digest = _sha256(tmp_out)
            os.replace(tmp_out, path)  # atomic: a concurrent build leaves one complete library
            with open(tmp_out + ".sha256", "w") as f:
                f.write(digest)
            os.replace(tmp_out + ".sha256", path + ".sha256")  # what is loaded is checked against it
    except OSError as e:  # a full disk
        raise BuildError(f"building the native step in {folder} failed ({e})") from e
    return path


def _sha256(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _verified(path: str) -> bool:
    """Whether ``path`` is a library this package built, byte for byte (the checksum written beside it): a
    truncated, empty or foreign file (loading a truncated one ends the process with SIGBUS) is removed with a
    warning, and built again."""
    if not os.path.exists(path):
        return False
    try:
        with open(path + ".sha256") as f:
            ok = f.read().strip() == _sha256(path)
    except OSError:
        ok = False
    if not ok:
        import warnings

        warnings.warn(f"mjx_ballcup: {path} does not match its checksum (truncated, foreign or from an older "
                      "version): building it again", stacklevel=3)
        for p in (path, path + ".sha256"):
            with contextlib.suppress(OSError):
                os.remove(p)
    return ok


def model_key(mj_model) -> int:
    """A key of the model's content (the first 8 bytes of the SHA-256 of its compiled binary, as a signed int64):
    what a compiled program names its model by, the same in every process that loads the same model."""
    import mujoco
    import numpy as np

    buf = np.zeros(mujoco.mj_sizeModel(mj_model), np.uint8)
    mujoco.mj_saveModel(mj_model, None, buf)
    return int(np.frombuffer(hashlib.sha256(buf.tobytes()).digest()[:8], np.int64)[0])


def register_model(mj_model) -> int:
    """Make ``mj_model`` known to the native step under :func:`model_key` and return the key. The caller keeps the
    model alive and unchanged for the process's lifetime (:func:`mjx_ballcup.physics.c.host_for` holds it); where
    another live model of the same content holds the key already, that one serves it (the same physics)."""
    register()
    key = model_key(mj_model)
    fn = _REGISTERED[0].MjxBallcupCRegisterModel
    fn.argtypes, fn.restype = [ctypes.c_int64, ctypes.c_void_p], ctypes.c_int
    with _LOCK:
        fn(key, mj_model._address)
    return key


def register() -> None:
    """Build (if needed), load and register the handler with XLA's CPU platform; idempotent."""
    import jax

    with _LOCK:
        if _REGISTERED:
            return
        path = library_path()
        try:
            lib = ctypes.cdll.LoadLibrary(path)
        except OSError as e:
            raise BuildError(f"loading {path} failed: {e}") from e
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.MjxBallcupCStep), platform="cpu")
        jax.ffi.register_ffi_target(START_TARGET, jax.ffi.pycapsule(lib.MjxBallcupCStart), platform="cpu")
        jax.ffi.register_ffi_target(STEP_MODEL_TARGET, jax.ffi.pycapsule(lib.MjxBallcupCStepModel), platform="cpu")
        jax.ffi.register_ffi_target(START_MODEL_TARGET, jax.ffi.pycapsule(lib.MjxBallcupCStartModel),
                                    platform="cpu")
        jax.ffi.register_ffi_target(GENERIC_TARGET, jax.ffi.pycapsule(lib.MjxBallcupCGenericStep), platform="cpu")
        _REGISTERED.append(lib)
