"""The train step's traced program, kept on disk beside JAX's compiled programs.

JAX's persistent compilation cache (``hrjax.compilation_cache``) saves the compile of a program
a process has seen before, not its tracing: to look a program up, JAX must trace the Python
function and lower it first. Tracing the full objective is Python work that grows with the
levels, scales and directions, not with the image (27 s of the test suite's cpu_test trainer
under load, docs/performance.md), and every restart, resume and fault-injection life paid it.

``cached_step`` exports the jitted step once with ``jax.export`` (its StableHLO, serialised),
writes it to ``<JAX's cache folder>/hrjax-traced/<key>``, and runs the exported program in this
and every later process, so the result of the first process and of a resumed one are the same
program's, bit for bit. The key hashes everything that can change what tracing produces: the
config, hrjax's own source files (Python and C++), the versions of jax, jaxlib, flax and optax,
JAX's configuration, the ``HRJAX_*`` environment, the devices and the arguments' shapes, dtypes,
shardings and tree. A change of any of them is a miss and traces again; a stale entry is never
run. An entry that cannot be read is a miss too.

Off by default: ``HRJAX_TRACE_CACHE=1`` turns it on (the test suite does), and
``HRJAX_TRACE_CACHE_DIR`` puts the entries elsewhere. On the idle 2-core machine a restart of
the same run took 0.67-0.89x the time it took with the compilation cache alone, but a first
start took 1.15-1.17x and a start that missed (a resume to more steps) 1.25-1.43x: XLA compiles
the exported program more slowly than the traced one (docs/performance.md).

It is used only where it can be: one process, on CPU, with the C++ kernels loaded (their FFI
targets and the named host callbacks are registered again without tracing,
``hrjax.kernels.host_callback.register_names``); elsewhere the step is traced as before.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import sys
from collections.abc import Callable, Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import jax

ENV_SWITCH = "HRJAX_TRACE_CACHE"
ENV_FOLDER = "HRJAX_TRACE_CACHE_DIR"
FOLDER_NAME = "hrjax-traced"
FORMAT = 1
# JAX settings that change how programs are cached or logged, not what tracing produces (the
# devices are keyed on their own, so the CPU device count is left out: `hrjax train` sets it,
# a process that calls train() leaves JAX's default); the others are all in the key, relevant
# or not.
_UNTRACED_SETTINGS = ("cache", "log", "explain", "timeout", "traceback", "dump", "profil", "mock", "platforms",
                      "num_cpu_devices")
_UNTRACED_ENV = ("HRJAX_CACHE_DIR", "HRJAX_COMPILATION_CACHE", ENV_SWITCH, ENV_FOLDER, "HRJAX_KITTI_SAMPLES")


def enabled_by_env() -> bool:
    """True when ``HRJAX_TRACE_CACHE=1`` (or true / yes / on)."""
    return os.environ.get(ENV_SWITCH, "0").strip().lower() in ("1", "true", "yes", "on")


def folder() -> Path | None:
    """Where entries go: ``$HRJAX_TRACE_CACHE_DIR``, else beside JAX's persistent compilation
    cache; None when the switch or that cache is off."""
    cache_dir = jax.config.jax_compilation_cache_dir
    if not enabled_by_env() or not cache_dir:
        return None
    return Path(os.environ.get(ENV_FOLDER) or Path(cache_dir) / FOLDER_NAME)


@functools.cache
def source_digest() -> str:
    """sha256 of hrjax's Python and C++ sources, names included."""
    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*")):
        if path.suffix in (".py", ".cc", ".h") and path.is_file():
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "none"


def _signature(leaf: Any) -> list[str]:
    sharding = getattr(leaf, "sharding", None)
    return [str(jax.numpy.shape(leaf)), str(jax.numpy.result_type(leaf)), repr(sharding)]


def key_parts(identity: Mapping[str, Any], args: tuple) -> dict[str, Any]:
    """What the key of a step of ``identity`` (JSON-able: what built the step) called on
    ``args`` hashes."""
    leaves, tree = jax.tree.flatten(args)
    return {
        "format": FORMAT,
        "identity": identity,
        "hrjax": source_digest(),
        "versions": {p: _version(p) for p in ("jax", "jaxlib", "flax", "optax")},
        "python": sys.version,
        "jax_config": {k: repr(v) for k, v in sorted(jax.config.values.items())
                       if not any(word in k for word in _UNTRACED_SETTINGS)},
        "env": {k: v for k, v in sorted(os.environ.items()) if k.startswith("HRJAX_") and k not in _UNTRACED_ENV},
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "devices": [str(d.platform) + ":" + str(d.device_kind) for d in jax.devices()],
        "processes": jax.process_count(),
        "tree": str(tree),
        "args": [_signature(leaf) for leaf in leaves],
    }


def _digest(parts: Mapping[str, Any]) -> str:
    """The hex key of an entry: ``key_parts``, hashed."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=repr).encode()).hexdigest()


def usable(platform: str) -> bool:
    """Whether a step on ``platform`` can be exported and loaded again here (see the module doc)."""
    from hrjax.kernels import host_callback, loader

    return (platform == "cpu" and jax.process_count() == 1 and folder() is not None
            and loader.enabled_by_env() and host_callback.ffi_available())


def _write(path: Path, header: dict, blob: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(json.dumps(header, default=repr).encode() + b"\n" + blob)
    os.replace(tmp, path)  # readers see the whole entry or none


def _read(path: Path) -> tuple[dict, bytes] | None:
    try:
        data = path.read_bytes()
        line, blob = data.split(b"\n", 1)
        return json.loads(line), blob
    except (OSError, ValueError):
        return None


class CachedStep:
    """``step`` (a ``jax.jit`` function of arrays, returning ``(state, metrics)`` where ``state``
    has the tree of the first argument and ``metrics`` is a dict of arrays) run from its
    exported program: ``lower(*args)`` and calls as the jitted step's.

    ``identity``: what built ``step``, JSON-able (the config, the role); the cache key starts
    from it. ``jit``: how the exported program is jitted here (its compiler options). A step
    that cannot be exported (a Python callback in it) runs as it is, with a warning.
    """

    def __init__(self, step, *, identity: Mapping[str, Any], jit: Callable = jax.jit,
                 cache_folder: Path | None = None):
        self._step, self._identity, self._jit = step, dict(identity), jit
        self._folder = cache_folder if cache_folder is not None else folder()
        self._runner = None
        self.loaded: bool | None = None  # after the first lower or call: True if read from the cache

    def lower(self, *args):
        self._prepare(args)
        if self._runner is self._step:
            return self._step.lower(*args)
        return self._runner.lower(*jax.tree.leaves(args))

    def __call__(self, *args):
        self._prepare(args)
        if self._runner is self._step:
            return self._step(*args)
        outs = self._runner(*jax.tree.leaves(args))
        count = self._state_tree.num_leaves
        return jax.tree.unflatten(self._state_tree, outs[:count]), dict(zip(self._metric_names, outs[count:]))

    def _prepare(self, args: tuple) -> None:
        if self._runner is not None:
            return
        leaves, self._in_tree = jax.tree.flatten(args)
        self._state_tree = jax.tree.structure(args[0])
        parts = key_parts(self._identity, args)
        path = self._folder / _digest(parts)
        exported = self._load(path)
        self.loaded = exported is not None
        if exported is None:
            try:
                exported, header = self._export(leaves)
            except Exception as err:  # noqa: BLE001 -- the step runs traced, as without the cache
                print(f"hrjax: the step is traced in every process ({type(err).__name__}: {err})",
                      file=sys.stderr, flush=True)
                self._runner = self._step
                return
            # What the key was made of, less the arguments' long list: two entries that should
            # have been one differ here.
            header["key"] = {k: v for k, v in parts.items() if k not in ("args", "tree")}
            try:
                _write(path, header, exported.serialize())
            except (OSError, ImportError) as err:  # no flatbuffers, a full disk: run it, keep nothing
                print(f"hrjax: the traced step is not kept ({type(err).__name__}: {err})", file=sys.stderr,
                      flush=True)
        self._runner = self._jit(exported.call)

    def _load(self, path: Path):
        from hrjax.kernels import host_callback

        entry = _read(path)
        if entry is None:
            return None
        header, blob = entry
        try:
            if not host_callback.register_names(header["host_functions"]):
                return None
            exported = jax.export.deserialize(bytearray(blob))
            self._metric_names = [str(name) for name in header["metrics"]]
        except Exception:  # noqa: BLE001 -- an unreadable entry is a miss: traced and written again
            return None
        return exported

    def _export(self, leaves: list) -> tuple[Any, dict]:
        from hrjax.kernels import host_callback, loader

        plain = getattr(self._step, "__wrapped__", self._step)  # the function under jax.jit
        in_tree, state_tree, names = self._in_tree, self._state_tree, []

        def flat(*leaves):
            state, metrics = plain(*jax.tree.unflatten(in_tree, leaves))
            if jax.tree.structure(state) != state_tree:
                raise ValueError("the step returns a state of another tree than it takes")
            names[:] = sorted(metrics)
            return (*jax.tree.leaves(state), *(metrics[name] for name in names))

        checks = [jax.export.DisabledSafetyCheck.custom_call(target) for target in loader.TARGETS]
        with host_callback.recording_names() as host_functions:
            exported = jax.export.export(jax.jit(flat), disabled_checks=checks)(*leaves)
        self._metric_names = list(names)
        return exported, {"metrics": self._metric_names, "host_functions": host_functions}


def cached_step(step, *, identity: Mapping[str, Any], platform: str, jit: Callable = jax.jit):
    """``CachedStep(step, ...)`` where the trace cache can be used (``usable``), else ``step``."""
    return CachedStep(step, identity=identity, jit=jit) if usable(platform) else step
