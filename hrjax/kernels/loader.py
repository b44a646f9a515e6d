"""Compile the C++ kernels once per machine and register their handlers with XLA's FFI.

The shared library is built with the system's C++ compiler against the FFI headers of the
installed jaxlib (so it always matches the running XLA) and cached under ``$HRJAX_CACHE_DIR``
(default ``$XDG_CACHE_HOME/hrjax`` or ``~/.cache/hrjax``; a per-user folder in the temporary
directory if that is not writable), keyed by the source, the jaxlib version, the compiler and
its flags. Concurrent processes (pytest-xdist
workers, one process per host) take a file lock, so one of them compiles and the others load.

Nothing here is required: without a compiler, or with ``HRJAX_CPU_KERNELS=0``, ``load()``
returns None and the warps run their pure-JAX implementation on CPU as on other platforms.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import getpass
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import jax
import jaxlib

_HERE = Path(__file__).parent
SOURCES = (*(_HERE / f"{name}_kernels.cc" for name in ("warp", "photometric", "camera")),
           _HERE / "host_callback.cc")
HEADERS = (_HERE / "parallel_for.h", _HERE / "camera.h")
# -fopenmp-simd: `#pragma omp simd` only (vectorised reductions), no OpenMP runtime;
# -fno-trapping-math: lets GCC turn float comparisons into selects (no value changes).
CXXFLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-fopenmp-simd", "-fno-trapping-math")
# Handler symbols in the library; each is registered under the same name.
TARGETS = tuple(
    f"hrjax_{op}_{dtype}"
    for op in ("bilinear_forward", "bilinear_backward_coords", "bilinear_backward_image",
               "splat_zbuffer", "photometric_error", "photometric_error_grad", "reproject",
               "reproject_grad")
    for dtype in ("f32", "f64")
) + ("hrjax_host_callback",)
ENV_SWITCH = "HRJAX_CPU_KERNELS"


class KernelBuildError(RuntimeError):
    """The C++ kernels could not be compiled or loaded."""


def enabled_by_env() -> bool:
    """False when ``HRJAX_CPU_KERNELS=0`` asks for the pure-JAX warps on CPU too."""
    return os.environ.get(ENV_SWITCH, "1").strip().lower() not in ("0", "false", "no", "off")


def cache_dir() -> Path:
    if os.environ.get("HRJAX_CACHE_DIR"):
        return Path(os.environ["HRJAX_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "hrjax"


def compiler() -> str | None:
    """The C++ compiler: ``$CXX``, else the first of c++, g++, clang++ on PATH."""
    if os.environ.get("CXX"):
        return os.environ["CXX"]
    return next((c for c in ("c++", "g++", "clang++") if shutil.which(c)), None)


def _user() -> str:
    try:
        return str(os.getuid())  # POSIX
    except AttributeError:
        return getpass.getuser()


def writable_cache_dir() -> Path:
    """``cache_dir()``, or a per-user folder in the temporary directory if that is not writable."""
    for candidate in (cache_dir(), Path(tempfile.gettempdir()) / f"hrjax-{_user()}"):
        try:
            candidate.mkdir(parents=True, exist_ok=True)
            if os.access(candidate, os.W_OK):
                return candidate
        except OSError:
            continue
    raise KernelBuildError(f"no writable cache folder for the kernels ({cache_dir()})")


def _library_path(cxx: str) -> Path:
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True, check=False)
    key = hashlib.sha256()
    sources = [path.read_bytes() for path in (*SOURCES, *HEADERS)]
    # The machine too: a home folder shared by x86-64 and ARM nodes with the same compiler.
    machine = f"{sys.platform}-{platform.machine()}".encode()
    for part in (*sources, jaxlib.__version__.encode(), cxx.encode(), machine,
                 version.stdout.encode(), " ".join(CXXFLAGS).encode()):
        key.update(part)
        key.update(b"\0")
    return writable_cache_dir() / f"hrjax_kernels-{key.hexdigest()[:16]}.so"


@contextlib.contextmanager
def _exclusive(lock_path: Path):
    """An inter-process lock on ``lock_path`` (flock on POSIX; elsewhere none: the build writes
    a temporary file and renames it, so concurrent builds are wasteful but safe)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    with open(lock_path, "a+") as lock:  # "a+": opening must not erase the holder's pid
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            # A build takes seconds; a longer wait means the holder is stopped or slow: say who.
            lock.seek(0)
            holder = lock.read().strip() or "unknown"
            print(f"hrjax: waiting for process {holder}, which holds {lock_path} (it is building "
                  "the CPU kernels)", file=sys.stderr, flush=True)
            fcntl.flock(lock, fcntl.LOCK_EX)
        lock.truncate(0)
        lock.write(str(os.getpid()))
        lock.flush()
        yield


def build(cxx: str | None = None) -> Path:
    """Compile the kernels unless a matching library is cached; returns its path."""
    cxx = cxx or compiler()
    if cxx is None:
        raise KernelBuildError("no C++ compiler found (set CXX, or install g++)")
    path = _library_path(cxx)
    if path.exists():
        return path
    with _exclusive(path.with_suffix(".lock")):
        if path.exists():  # another process built it while this one waited
            return path
        # Seconds, once per machine: say so, or the first warp looks hung.
        print(f"hrjax: compiling the CPU kernels into {path} (once per machine)",
              file=sys.stderr, flush=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".so.tmp")
        os.close(fd)
        cmd = [cxx, *CXXFLAGS, f"-I{jax.ffi.include_dir()}", *map(str, SOURCES), "-o", tmp]
        result = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            os.unlink(tmp)
            tail = "\n".join(result.stderr.strip().splitlines()[-15:])
            raise KernelBuildError(f"{' '.join(cmd)} failed ({result.returncode}):\n{tail}")
        os.replace(tmp, path)
    return path


@functools.cache
def load() -> ctypes.CDLL | None:
    """Build (if needed), load and register the kernels once per process; None if unavailable.

    A failed build warns once with the compiler's message and leaves the pure-JAX warps in use.
    """
    if not enabled_by_env():
        return None
    try:
        lib = ctypes.CDLL(str(build()))
        for name in TARGETS:
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)), platform="cpu")
    except (KernelBuildError, OSError, AttributeError, subprocess.SubprocessError) as error:
        warnings.warn(
            f"hrjax: CPU warp kernels unavailable, using the pure-JAX warps on CPU ({error})",
            RuntimeWarning, stacklevel=2,
        )
        return None
    return lib


def available() -> bool:
    """Whether the CPU kernels are built and registered (builds them on the first call)."""
    return load() is not None
