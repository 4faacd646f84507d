"""XLA flags that MJX needs on the CPU, appended to (never replacing) the user's own ``XLA_FLAGS``.

With XLA's default CPU pipeline (jax >= 0.7) a batched MJX step runs hundreds of times slower than
with the fusion emitters disabled (jax issue 33761); measured here: a batch-16 scan at 32 env-steps/s
with the defaults, about 11,000 with ``--xla_cpu_use_fusion_emitters=false``. The concurrency-optimised
scheduler was seen to deadlock batches above 256 per device, so it is disabled too.

The flags must be in the environment before jax initialises its CPU backend, which is why
``mjx_ballcup/__init__.py`` calls :func:`configure` before anything imports jax. Set
``MJX_BALLCUP_XLA_DEFAULTS=1`` to leave ``XLA_FLAGS`` untouched (the benchmarks use it to show what
the flags do).

:func:`configure` also turns on JAX's persistent compilation cache in a user cache folder
(``$XDG_CACHE_HOME/mjx_ballcup/jax`` or ``~/.cache/mjx_ballcup/jax``) for every program, however short its
compile, so a second run of the same program loads it instead of compiling again; ``JAX_COMPILATION_CACHE_DIR``
set by the user wins, and ``MJX_BALLCUP_NO_CACHE=1`` turns the cache off.
"""

from __future__ import annotations

import os
import sys
import warnings

CPU_FLAGS = (
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_cpu_enable_concurrency_optimized_scheduler=false",
)


def merged_flags(existing: str, wanted=CPU_FLAGS) -> str:
    """Return ``existing`` with each flag of ``wanted`` appended unless the user already set it."""
    parts = existing.split()
    names = {p.split("=", 1)[0] for p in parts}
    for flag in wanted:
        if flag.split("=", 1)[0] not in names:
            parts.append(flag)
    return " ".join(parts)


def cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "mjx_ballcup", "jax")


def unusable_cache(folder: str | None = None) -> str | None:
    """Why ``folder`` (default :func:`cache_dir`) cannot hold a cache (it cannot be made or written: a read-only
    home, ``XDG_CACHE_HOME`` naming a file, a full disk), or None where it can."""
    folder = cache_dir() if folder is None else folder
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as e:
        return f"{type(e).__name__}: {e}"
    return None if os.access(folder, os.W_OK | os.X_OK) else f"{folder} is not writable"


def configure_cache() -> None:
    """JAX's persistent compilation cache on (read by jax from the environment when it is imported). Where the
    cache folder is not usable, one warning says why and nothing is cached (the C backend then builds its native
    step in a temporary folder: :mod:`mjx_ballcup.physics.c_ffi`)."""
    if os.environ.get("MJX_BALLCUP_NO_CACHE", "") == "1":
        return
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        why = unusable_cache()
        if why is not None:
            warnings.warn(f"the cache folder {cache_dir()} is not usable ({why}): compiled programs are not kept "
                          f"between runs; point XDG_CACHE_HOME at a writable folder, or set MJX_BALLCUP_NO_CACHE=1",
                          RuntimeWarning, stacklevel=2)
            return
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", cache_dir())
    # every program, however quickly it compiles: the main job's 190-odd small ones (start states, imitation, the
    # bookkeeping) cost about 3 s to compile again in each process, about 2 MB to keep
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    if "jax" in sys.modules:  # jax read its environment already: set the options directly
        import jax

        if not jax.config.jax_compilation_cache_dir:
            jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


def backend_initialised() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge._backends)  # noqa: SLF001
    except Exception:  # pragma: no cover - private API moved
        return True


def configure() -> None:
    """Append :data:`CPU_FLAGS` to ``XLA_FLAGS`` (idempotent), turn the compilation cache on; warn if jax is
    already initialised."""
    configure_cache()
    if os.environ.get("MJX_BALLCUP_XLA_DEFAULTS", "") == "1":
        return
    new = merged_flags(os.environ.get("XLA_FLAGS", ""))
    if new == os.environ.get("XLA_FLAGS", ""):
        return
    if "jax" in sys.modules:
        if backend_initialised():
            warnings.warn(
                "jax was initialised before mjx_ballcup could set XLA_FLAGS; MJX may run very slowly on "
                f"the CPU. Import mjx_ballcup first, or export XLA_FLAGS='{new}'.",
                RuntimeWarning,
                stacklevel=3,
            )
    os.environ["XLA_FLAGS"] = new


def set_host_device_count(n: int) -> None:
    """Ask XLA for ``n`` CPU devices (must run before jax initialises); for sharding over host cores."""
    flags = [p for p in os.environ.get("XLA_FLAGS", "").split() if not p.startswith("--xla_force_host_platform_device_count")]
    flags.append(f"--xla_force_host_platform_device_count={int(n)}")
    os.environ["XLA_FLAGS"] = " ".join(flags)
