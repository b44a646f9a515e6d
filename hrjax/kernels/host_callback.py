"""``host_callback``: ``jax.pure_callback`` that also runs inside a program on several CPU devices.

``jax.pure_callback`` first copies its operands onto CPU device 0. Inside a program that runs on
several CPU devices (``shard_map`` over fake CPU devices, ``hrjax train --devices N`` on CPU),
device 0 is busy with its own shard, possibly waiting at a collective for the very shard whose
callback waits for the copy: the step deadlocks until XLA's rendezvous aborts the process. On
CPU, ``host_callback`` calls the Python function through the ``hrjax_host_callback`` FFI handler
(``host_callback.cc``) with NumPy views of the operands where they are; on GPU and TPU, and on
CPU when the kernels are unavailable, it is ``jax.pure_callback`` (there device 0 of the CPU is
idle, so the copy cannot wait on the program).

The compiled program names the function by a key, not by its address (see host_callback.cc):
with a ``name`` that the caller keeps for the same behaviour, the key is stable across
processes and a program from JAX's persistent compilation cache calls this process's function;
without one, the key is random per process, so a cached program can never reach it.
"""

from __future__ import annotations

import ast
import contextlib
import ctypes
import functools
import hashlib
import math
import re
import secrets
import sys
import traceback
from collections.abc import Callable, Iterator

import jax
import numpy as np

from hrjax.kernels import loader
from hrjax.kernels.ops import pcast_like

TARGET = "hrjax_host_callback"

_SIGNATURE = ctypes.CFUNCTYPE(
    ctypes.c_int32,  # 0 on success
    ctypes.c_int64,  # number of operands
    ctypes.c_int64,  # number of results
    ctypes.POINTER(ctypes.c_void_p),  # data pointers: operands, then results
    ctypes.POINTER(ctypes.c_int32),  # XLA_FFI_DataType of each
    ctypes.POINTER(ctypes.c_int64),  # rank of each
    ctypes.POINTER(ctypes.c_int64),  # their dimensions, concatenated
    ctypes.c_void_p,  # message buffer for an error
    ctypes.c_int64,  # its capacity in bytes
)

# XLA_FFI_DataType (xla/ffi/api/c_api.h) -> NumPy.
_DTYPES = {
    1: np.bool_, 2: np.int8, 3: np.int16, 4: np.int32, 5: np.int64, 6: np.uint8, 7: np.uint16,
    8: np.uint32, 9: np.uint64, 10: np.float16, 11: np.float32, 12: np.float64,
    15: np.complex64, 18: np.complex128,
}


def _view(address: int, dtype_code: int, shape: tuple[int, ...]) -> np.ndarray:
    dtype = np.dtype(_DTYPES[dtype_code])
    size = math.prod(shape) * dtype.itemsize
    if size == 0:
        return np.zeros(shape, dtype)
    raw = (ctypes.c_char * size).from_address(address)
    return np.frombuffer(raw, dtype).reshape(shape)


def _write_message(buffer: int, capacity: int, text: str) -> None:
    data = text.encode("utf-8", "replace")[: max(capacity - 1, 0)]
    ctypes.memmove(buffer, data + b"\0", len(data) + 1)


@functools.cache
def _trampoline(fn: Callable) -> tuple[object, int]:
    """The ctypes callback of ``fn`` and its address; cached, so it lives as long as the process
    (XLA keeps the address in compiled programs)."""

    def call(num_args, num_rets, data, dtypes, ranks, dims, message, capacity):
        try:
            arrays, offset = [], 0
            for i in range(num_args + num_rets):
                shape = tuple(dims[offset + k] for k in range(ranks[i]))
                offset += ranks[i]
                arrays.append(_view(data[i], dtypes[i], shape))
            operands, results = arrays[:num_args], arrays[num_args:]
            for x in operands:
                x.flags.writeable = False  # XLA's buffers: read them, never keep or change them
            values = jax.tree.leaves(fn(*operands))
            if len(values) != len(results):
                raise ValueError(f"{fn!r} returned {len(values)} arrays, expected {len(results)}")
            for i, (value, out) in enumerate(zip(values, results)):
                value = np.asarray(value)
                if value.shape != out.shape:
                    raise ValueError(f"result {i} of {fn!r} has shape {value.shape}, expected {out.shape}")
                np.copyto(out, value, casting="same_kind")
            return 0
        except BaseException as err:  # noqa: BLE001 -- reported through XLA as the step's error
            traceback.print_exc(file=sys.stderr)
            _write_message(message, capacity, f"{type(err).__name__}: {err}")
            return 1

    callback = _SIGNATURE(call)
    return callback, ctypes.cast(callback, ctypes.c_void_p).value


def ffi_available() -> bool:
    """Whether the FFI host callback is registered (the CPU kernels built and loaded)."""
    return loader.load() is not None


_NAMED: dict[str, Callable] = {}


def stable_key(name: str) -> int:
    """The int64 key of a named host function: the same in every process."""
    return int.from_bytes(hashlib.blake2b(name.encode("utf-8"), digest_size=8).digest(), "little", signed=True)


@functools.cache
def _registered_key(fn: Callable, name: str | None) -> int:
    """Registers ``fn``'s trampoline with the FFI handler (once) and returns its key."""
    if name is not None:
        if _NAMED.setdefault(name, fn) is not fn:
            raise ValueError(f"host_callback: the name {name!r} already stands for {_NAMED[name]!r}, not {fn!r}")
        key = stable_key(name)
    else:
        key = secrets.randbits(63)
    _, address = _trampoline(fn)
    lib = loader.load()
    lib.hrjax_register_host_function.argtypes = (ctypes.c_int64, ctypes.c_void_p)
    lib.hrjax_register_host_function.restype = None
    lib.hrjax_register_host_function(key, address)
    return key


# Named host functions that a program loaded without tracing (hrjax.trace_cache) may call: a
# module that names its functions registers a factory for the name's prefix at import, so that
# the name alone, read back from a cache entry, gives the function again.
_FACTORIES: dict[str, Callable[..., Callable]] = {}
_RECORDERS: list[list[str]] = []
_NAME = re.compile(r"^([\w.]+)\((.*)\)$")


def provide(prefix: str, factory: Callable[..., Callable]) -> None:
    """Names ``prefix(k=v, ...)`` stand for ``factory(k=v, ...)`` (values are Python literals)."""
    _FACTORIES[prefix] = factory


def _from_name(name: str) -> Callable | None:
    match = _NAME.match(name)
    factory = _FACTORIES.get(match.group(1)) if match else None
    if factory is None:
        return None
    try:
        call = ast.parse(f"f({match.group(2)})", mode="eval").body
        kwargs = {k.arg: ast.literal_eval(k.value) for k in call.keywords}
    except (SyntaxError, ValueError):
        return None
    return None if call.args else factory(**kwargs)


@contextlib.contextmanager
def recording_names() -> Iterator[list[str]]:
    """The names of the host functions that the programs traced inside the block call."""
    names: list[str] = []
    _RECORDERS.append(names)
    try:
        yield names
    finally:
        _RECORDERS.remove(names)


def register_names(names) -> bool:
    """Registers the named host functions ``names`` with the FFI handler, as tracing a program
    that calls them would; False if a name has no factory (``provide``) or the kernels are
    unavailable."""
    if not names:
        return True
    if not ffi_available():
        return False
    for name in names:
        fn = _NAMED.get(name) or _from_name(name)
        if fn is None:
            return False
        _registered_key(fn, name)
    return True


def _ffi_callback(fn, results, *args, vmap_method, name):
    key = _registered_key(fn, name)
    if name is not None:
        for names in _RECORDERS:
            if name not in names:
                names.append(name)
    flat_results, tree = jax.tree.flatten(results)
    outputs = jax.ffi.ffi_call(TARGET, tuple(flat_results), vmap_method=vmap_method)(*args, key=np.int64(key))
    return jax.tree.unflatten(tree, pcast_like(list(outputs), args))


def host_callback(fn: Callable, result_shape_dtypes, *args, vmap_method: str = "broadcast_all",
                  name: str | None = None):
    """``jax.pure_callback(fn, result_shape_dtypes, *args, vmap_method=vmap_method)``, safe inside
    programs on several CPU devices.

    ``fn`` receives read-only NumPy arrays (valid during the call only) and returns arrays of
    ``result_shape_dtypes``' shapes; it must be hashable (a function or ``functools.partial``
    made once: each distinct ``fn`` keeps a small ctypes trampoline for the life of the process).
    An exception in ``fn`` fails the jitted call with its message.
    ``name``: an identity that stands for the same behaviour in every process (for example
    "hrjax.augment.telea(radius=3)"), so that programs calling ``fn`` can come from the persistent
    compilation cache; one ``fn`` per name in a process. None: a key of this process only.
    """
    def fallback(*args):
        outputs = jax.pure_callback(fn, result_shape_dtypes, *args, vmap_method=vmap_method)
        return pcast_like(outputs, args)

    if not (loader.enabled_by_env() and jax.default_backend() == "cpu" and ffi_available()):
        return fallback(*args)
    return jax.lax.platform_dependent(
        *args,
        cpu=lambda *a: _ffi_callback(fn, result_shape_dtypes, *a, vmap_method=vmap_method, name=name),
        default=fallback,
    )
