"""Devices, the data mesh, multi-host start-up and batch placement.

One process per host; every host runs the same program. ``maybe_initialize_distributed`` calls
``jax.distributed.initialize()`` when the environment asks for it:
- ``JAX_COORDINATOR_ADDRESS`` (host:port of process 0), with ``JAX_NUM_PROCESSES`` and
  ``JAX_PROCESS_ID``, or
- ``HRJAX_DISTRIBUTED=1``: let JAX detect the cluster (SLURM, Open MPI, Cloud TPU, ...).
The mesh then spans the devices of all hosts; every host enumerates the same global batches and
loads its ``batch_size / process_count`` examples of each (``BatchIterator(shard=...)``), and
``shard_batch`` assembles the global array with ``jax.make_array_from_process_local_data``, so
N hosts train on exactly the batches of one. On CPU the hosts' collectives go through gloo.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np

from hrjax.config import Config
from hrjax.errors import HrjaxError
from hrjax.kernels import host_callback
from hrjax.train.state import DATA_AXIS

_FORCE_FLAG = "--xla_force_host_platform_device_count"


def request_cpu_devices(count: int) -> None:
    """Ask for ``count`` (fake) CPU devices; must run before JAX initialises a backend.

    Harmless on GPU/TPU machines (only the CPU backend is affected). When JAX is already running
    with fewer devices, ``make_data_mesh`` reports it.
    """
    if count < 1:
        raise HrjaxError(f"--devices {count}: must be at least 1")
    if _FORCE_FLAG in os.environ.get("XLA_FLAGS", ""):
        return  # the user's XLA_FLAGS decide
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", int(count))
    except RuntimeError:  # a backend is already initialised: keep what it has
        pass


def maybe_initialize_distributed(environ: Mapping[str, str] | None = None) -> bool:
    """Calls ``jax.distributed.initialize`` when the environment says so; True if it did."""
    environ = os.environ if environ is None else environ
    address = environ.get("JAX_COORDINATOR_ADDRESS", "")
    auto = environ.get("HRJAX_DISTRIBUTED", "").strip().lower() in ("1", "true", "yes", "on")
    if not address and not auto:
        return False
    import jax

    kwargs = {}
    if address:
        kwargs["coordinator_address"] = address
        for name, key in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID")):
            if environ.get(key, ""):
                try:
                    kwargs[name] = int(environ[key])
                except ValueError:
                    raise HrjaxError(f"environment: {key}={environ[key]!r} is not an integer") from None
    if not jax.config.jax_cpu_collectives_implementation:  # the default since jax 0.5 or so
        # CPU devices of several processes need a collectives library (GPU/TPU bring their own).
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kwargs)
    return True


def make_data_mesh(num_devices: int | None = None):
    """A 1-D mesh with axis "data" over the first ``num_devices`` devices (default: all of them,
    across hosts)."""
    import jax
    from jax.sharding import Mesh

    devices = jax.devices()
    if num_devices is None:
        num_devices = len(devices)
    if num_devices < 1 or num_devices > len(devices):
        kind = devices[0].platform
        raise HrjaxError(
            f"--devices {num_devices}: {len(devices)} {kind} device(s) available"
            + (" (on CPU, start a fresh process so --devices can fake them)" if kind == "cpu" else "")
        )
    if jax.process_count() > 1 and num_devices != len(devices):
        raise HrjaxError(f"--devices {num_devices}: a multi-host run uses all {len(devices)} devices")
    return Mesh(np.array(devices[:num_devices]), (DATA_AXIS,))


def check_batch_split(global_batch_size: int, mesh) -> None:
    """The global batch must split evenly over the devices (and so over the hosts)."""
    num_devices = mesh.devices.size
    if global_batch_size % num_devices:
        raise HrjaxError(
            f"train.batch_size {global_batch_size} does not split over {num_devices} devices "
            "(use a multiple of the device count)"
        )


def check_telea_on_cpu_devices(config: Config, mesh) -> None:
    """The Telea filler on several CPU devices needs the FFI host callback (jax.pure_callback
    deadlocks there, ``hrjax.kernels.host_callback``): a clear error instead of a hung step."""
    cpu_devices = [d for d in mesh.devices.flat if d.platform == "cpu"]
    uses_telea = config.augment.enabled and config.augment.filler == "telea"
    if uses_telea and len(cpu_devices) > 1 and not host_callback.ffi_available():
        raise HrjaxError(
            f"augment.filler=telea on {len(cpu_devices)} CPU devices needs hrjax's CPU kernels (its host "
            "callback; jax.pure_callback deadlocks a program on several CPU devices), and they are off or "
            "failed to build (HRJAX_CPU_KERNELS, a C++ compiler): use --set augment.filler=diffuse, or one device"
        )


def shard_batch(local_batch: Mapping[str, np.ndarray], mesh) -> dict:
    """Global arrays split over the mesh's "data" axis from this host's examples."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec as P

    sharding = NamedSharding(mesh, P(DATA_AXIS))
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local_batch.items()}


def replicated(mesh):
    """The sharding of a value held whole by every device of the mesh."""
    from jax.sharding import NamedSharding, PartitionSpec as P

    return NamedSharding(mesh, P())


def replicate(tree, mesh):
    """Every leaf copied to every device of the mesh (identical values on all hosts)."""
    import jax

    sharding = replicated(mesh)

    def place(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(place, tree)


# Long enough for the slowest host to compile a paper-scale step on a CPU.
HOSTS_MEET_TIMEOUT_S = 3600


def wait_for_hosts(name: str, timeout_s: float = HOSTS_MEET_TIMEOUT_S, *, barrier=None) -> None:
    """Blocks until every process reaches the barrier ``name`` (unique per use); a no-op on one host.

    The hosts meet through the coordination service and not through a device collective: gloo
    gives the hosts 30 s to form a device clique at its first collective (its key-value lookups
    have a fixed deadline), so a host that compiles its step or evaluates longer than the others
    would make their first step fail. ``barrier(key=..., timeout_ms=...)`` defaults to Orbax's
    barrier on the distributed client; tests pass a stand-in.
    """
    import jax

    if jax.process_count() == 1 and barrier is None:
        return
    if barrier is None:
        from orbax.checkpoint import multihost

        barrier = multihost.get_barrier_sync_fn()
    try:
        barrier(key=name, timeout_ms=int(timeout_s * 1000))
    except Exception as err:  # the client raises JaxRuntimeError(DEADLINE_EXCEEDED ...)
        raise HrjaxError(
            f"host {jax.process_index()} waited {timeout_s:.0f} s at {name!r} for the other hosts "
            f"({type(err).__name__}: {err})"
        ) from err


FOUND_BY_ANOTHER_HOST = "unreadable (found by another host)"


def merge_unreadable(local: Mapping[int, str], gathered: np.ndarray) -> dict[int, str]:
    """The union of ``local`` {index: reason} and every host's indices in ``gathered``
    ((hosts, capacity) int64, -1 padded); an index another host found gets a generic reason."""
    union = dict(local)
    for index in np.unique(gathered[gathered >= 0]):
        union.setdefault(int(index), FOUND_BY_ANOTHER_HOST)
    return union


def unreadable_exchange(capacity: int, allgather=None):
    """``exchange`` for ``BatchIterator``: the union of the hosts' unreadable examples, through
    one all-gather per batch of ``capacity`` indices per host (``max_skipped + 1`` is enough: a
    host with more already exceeds the budget, and the union then does too).

    ``allgather`` (this host's (capacity,) int32 -> every host's, stacked) defaults to
    ``multihost_utils.process_allgather``; tests pass one of threads.
    """
    if allgather is None:
        from jax.experimental import multihost_utils

        allgather = multihost_utils.process_allgather

    def exchange(local: Mapping[int, str]) -> dict[int, str]:
        # int32 on the wire: JAX's default without x64; a dataset index fits it
        mine = np.full((capacity,), -1, np.int32)
        indices = sorted(local)[:capacity]
        mine[:len(indices)] = indices
        gathered = np.asarray(allgather(mine))
        return merge_unreadable(local, gathered.reshape(-1, capacity).astype(np.int64))

    return exchange
