"""JAX's persistent compilation cache for the ``hrjax`` commands.

The train step compiles for tens of seconds on CPU, and so does every restart, resume,
``predict`` and ``evaluate`` without a cache. ``enable()`` points JAX's persistent cache at a
folder under the hrjax cache (``$HRJAX_CACHE_DIR``, default ``~/.cache/hrjax``), one subfolder
per machine type: a folder shared by nodes with different CPUs must not hand AVX-512 code to a
node without it. The commands call it; library code does not change the process's JAX
configuration, so a notebook calls it itself if it wants the cache.

``HRJAX_COMPILATION_CACHE=0`` turns it off; a cache folder already configured for JAX
(``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is kept as it is. The C++ kernels are
registered by name and the host callback by a key (see ``hrjax.kernels.host_callback``), so a
program loaded from the cache calls this process's functions, never an address of another.
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
from pathlib import Path

ENV_SWITCH = "HRJAX_COMPILATION_CACHE"


def enabled_by_env() -> bool:
    """False when ``HRJAX_COMPILATION_CACHE=0`` (or false / no / off)."""
    return os.environ.get(ENV_SWITCH, "1").strip().lower() not in ("0", "false", "no", "off")


def machine_tag() -> str:
    """``<os>-<arch>-<hash of the CPU's feature flags>``: programs compiled for this CPU."""
    flags = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as cpuinfo:
            flags = next((line for line in cpuinfo if line.startswith(("flags", "Features"))), "")
    except OSError:
        pass
    digest = hashlib.sha256((platform.processor() + flags).encode()).hexdigest()[:10]
    return f"{sys.platform}-{platform.machine()}-{digest}"


def cache_folder() -> Path:
    """Where ``enable()`` puts the compiled programs of this machine."""
    from hrjax.kernels.loader import writable_cache_dir

    return writable_cache_dir() / "compiled" / machine_tag()


def enable() -> Path | None:
    """Turns on JAX's persistent compilation cache (before the first compilation); returns the
    folder in use, or None when the environment switch turns it off."""
    import jax

    if not enabled_by_env():
        return None
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return Path(configured)
    try:
        folder = cache_folder()
        folder.mkdir(parents=True, exist_ok=True)
    except (OSError, RuntimeError):
        return None  # no writable cache folder: compile as without a cache
    jax.config.update("jax_compilation_cache_dir", str(folder))
    return folder
