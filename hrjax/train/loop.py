"""The training loop: data, mesh, step, metrics, checkpoints; resumes from a work directory.

``train(config, workdir)`` trains until ``config.train.num_steps`` completed steps. A work
directory with checkpoints resumes from the newest: parameters, BatchNorm statistics, optimiser
state, step, PRNG key and data position are restored, so k steps + resume + k steps give the
parameters of 2k straight steps bit for bit. A checkpoint is written every
``train.checkpoint_every`` steps and at exit, including Ctrl-C and exceptions.

Faults (docs/fault_tolerance.md): one process trains a work directory at a time (DIR/.lock);
a damaged newest checkpoint is reported and the next older one resumed; an unreadable frame is
skipped and counted (``data/skipped``, at most ``data.max_skipped``); a non-finite step changes
nothing and is counted (``train/skipped_steps``), ``train.max_nonfinite_in_a_row`` of them stop.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hrjax.config import Config, pretrained_warning

METRICS_FILE = "metrics.jsonl"


@dataclasses.dataclass
class TrainResult:
    """What ``train`` leaves behind: the final state (global arrays), its step and last metrics;
    ``evaluations``: the held-out evaluations of this call (``{"step", "eval/...": value}``)."""

    state: Any
    graphdef: Any
    step: int
    final_loss: float
    metrics: dict[str, float]
    workdir: Path
    resumed_from: int | None
    evaluations: list[dict[str, float]] = dataclasses.field(default_factory=list)


class HeldOutEvaluator:
    """Scores the train state on the run's held-out set (``hrjax.eval.heldout``) in eval mode."""

    def __init__(self, config: Config, heldout):
        from hrjax.inference import fresh_predictor

        self.heldout = heldout
        self.predictor = fresh_predictor(config)  # its weights are replaced at every call

    def __call__(self, state) -> dict[str, float]:
        from hrjax.eval.heldout import evaluate, flat_metrics

        self.predictor.set_weights(state.params, state.batch_stats)
        metrics, _, _ = evaluate(self.predictor, self.heldout)
        return flat_metrics(metrics)


def check_host_callbacks(config: Config, mesh) -> None:
    """The Telea filler on several CPU devices needs the FFI host callback (jax.pure_callback
    deadlocks there, ``hrjax.kernels.host_callback``): a clear error instead of a hung step."""
    from hrjax.errors import HrjaxError
    from hrjax.kernels.host_callback import ffi_available

    cpu_devices = [d for d in mesh.devices.flat if d.platform == "cpu"]
    uses_telea = config.augment.enabled and config.augment.filler == "telea"
    if uses_telea and len(cpu_devices) > 1 and not ffi_available():
        raise HrjaxError(
            f"augment.filler=telea on {len(cpu_devices)} CPU devices needs hrjax's CPU kernels (its host "
            "callback; jax.pure_callback deadlocks a program on several CPU devices), and they are off or "
            "failed to build (HRJAX_CPU_KERNELS, a C++ compiler): use --set augment.filler=diffuse, or one device"
        )


def make_evaluator(config: Config, workdir: Path) -> HeldOutEvaluator | None:
    """The evaluator of ``train.eval_every``, or None (off, or no held-out set: a warning)."""
    if config.train.eval_every <= 0:
        return None
    from hrjax.eval.heldout import heldout_set

    heldout = heldout_set(config, workdir)
    if heldout is None:
        print(f"hrjax train: train.eval_every is set but data.dataset {config.data.dataset!r} has no held-out "
              "set (kitti_odom: data.eval_sequence; kitti_raw: data.eval_split_file and data.eval_gt_depths); "
              "training without held-out evaluation", file=sys.stderr)
        return None
    return HeldOutEvaluator(config, heldout)


def ensure_synthetic(config: Config, workdir: str | Path) -> Path:
    """Renders the synthetic world the config names, unless it is already there; returns its root.

    Rendering goes to a temporary folder renamed at the end, so an interrupted render is redone.
    """
    from hrjax.data import synthetic_root

    root = synthetic_root(config.data, workdir)
    if (root / "sequences").is_dir():
        return root
    from hrjax.data.synthetic import write_dataset

    data = config.data
    tmp = root.with_name(f"{root.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    write_dataset(tmp, data.synthetic_sequences, data.synthetic_frames, data.height, data.width,
                  data.synthetic_seed)
    try:
        tmp.rename(root)
    except OSError:  # another process (host) finished first
        if not (root / "sequences").is_dir():
            raise
        shutil.rmtree(tmp, ignore_errors=True)
    return root


def build_source(config: Config, workdir: str | Path):
    """The pair source of ``config.data`` (rendering the synthetic world when needed)."""
    from hrjax.data import make_pair_source

    data = config.data
    root = ensure_synthetic(config, workdir) if data.dataset == "synthetic" else Path(data.root)
    return make_pair_source(
        dataset=data.dataset,
        root=str(root),
        split_file=data.split_file or None,
        sequences=tuple(data.sequences) or None,
        height=data.height,
        width=data.width,
        intrinsics_file=data.intrinsics_file or None,
    )


class MetricsLog:
    """DIR/metrics.jsonl (one JSON object per logged step) and TensorBoard when installed.

    TensorBoard summaries use ``tensorboardX`` or, failing that, ``flax.metrics.tensorboard``
    (needs TensorFlow); without either only the JSON lines are written.
    """

    def __init__(self, workdir: Path, *, resume_step: int, enabled: bool = True):
        self.path = workdir / METRICS_FILE
        self.enabled = enabled
        self._file = None
        self._tb = None
        if not enabled:
            return
        self._truncate_after(resume_step)
        self._file = open(self.path, "a")
        self._tb = _tensorboard_writer(workdir / "tensorboard")

    def _truncate_after(self, step: int) -> None:
        """Drops lines of steps after the checkpoint a run resumes from (they will be redone)."""
        if not self.path.exists():
            return
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                if json.loads(line).get("step", 0) <= step:
                    kept.append(line)
            except json.JSONDecodeError:
                continue  # a line cut by a crash
        from hrjax.train.checkpoint import write_atomically

        write_atomically(self.path, "".join(f"{line}\n" for line in kept))  # a kill here loses nothing

    def write(self, record: Mapping[str, float]) -> None:
        if not self.enabled:
            return
        self._file.write(json.dumps(record, allow_nan=True) + "\n")
        self._file.flush()
        if self._tb is not None:
            step = int(record["step"])
            for name, value in record.items():
                if name != "step":
                    self._tb.scalar(name, value, step)

    def __enter__(self) -> "MetricsLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None


class _ScalarWriter:
    def __init__(self, scalar: Callable[[str, float, int], None], flush: Callable[[], None], close):
        self.scalar, self.flush, self._close = scalar, flush, close

    def close(self) -> None:
        self.flush()
        self._close()


def _tensorboard_writer(logdir: Path) -> _ScalarWriter | None:
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        pass
    else:
        writer = SummaryWriter(str(logdir))
        return _ScalarWriter(writer.add_scalar, writer.flush, writer.close)
    try:
        from flax.metrics import tensorboard
    except ImportError:  # flax.metrics.tensorboard imports TensorFlow
        return None
    writer = tensorboard.SummaryWriter(str(logdir))
    return _ScalarWriter(writer.scalar, writer.flush, writer.close)


def _host_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    import jax

    values = jax.device_get(dict(metrics))
    return {name: float(np.asarray(value)) for name, value in values.items()}


def _record(step: int, metrics: Mapping[str, float], steps_per_sec: float,
            data_wait_ms: float = math.nan, data_skipped: int = 0) -> dict[str, float]:
    """One metrics.jsonl line. ``data/wait_ms``: per step, how long the loop waited for the loader
    after dispatching the step (0 while the loader keeps up; near the step time when it is the
    bottleneck). ``data/skipped``: unreadable examples skipped so far; ``train/skipped_steps``:
    steps whose update was discarded as non-finite so far (both over the whole run)."""
    record: dict[str, Any] = {"step": step, "loss": metrics["loss"]}
    record.update((k, v) for k, v in metrics.items() if k not in ("loss", "skipped", "nonfinite"))
    record["steps_per_sec"] = steps_per_sec
    record["data/wait_ms"] = data_wait_ms
    record["skipped"] = int(metrics["skipped"])
    record["train/skipped_steps"] = int(metrics["skipped"])
    record["data/skipped"] = int(data_skipped)
    return record


class NonfiniteGuard:
    """Counts the non-finite (skipped) steps in a row; more than the config allows stop the run.

    The loop hands it each step's metrics and reads the previous step's flag, which is done by
    then, so the check does not wait for the step just dispatched.
    """

    def __init__(self, config: Config):
        self.limit = int(config.train.max_nonfinite_in_a_row)
        self.learning_rate = config.optim.learning_rate
        self.in_a_row = 0
        self._pending = None  # (step, metrics) not checked yet

    def push(self, step: int, metrics) -> None:
        self.flush()
        self._pending = (step, metrics)

    def flush(self) -> None:
        if self._pending is None:
            return
        step, metrics = self._pending
        self._pending = None
        self.in_a_row = self.in_a_row + 1 if float(np.asarray(metrics["nonfinite"])) > 0 else 0
        if self.in_a_row >= self.limit:
            from hrjax.errors import HrjaxError

            raise HrjaxError(
                f"steps {step - self.in_a_row + 1}-{step}: {self.in_a_row} steps in a row had a non-finite loss "
                f"or gradient and changed nothing ({int(np.asarray(metrics['skipped']))} in all; "
                f"train.max_nonfinite_in_a_row={self.limit}); likely causes: a learning rate too high "
                f"(optim.learning_rate={self.learning_rate:g}) or bad data (NaN or infinite pixels, a "
                "degenerate intrinsics matrix)")


def last_logged_loss(workdir: str | Path) -> float:
    path = Path(workdir) / METRICS_FILE
    if path.exists():
        for line in reversed(path.read_text().splitlines()):
            try:
                return float(json.loads(line)["loss"])
            except (json.JSONDecodeError, KeyError):
                continue
    return math.nan


def train(
    config: Config,
    workdir: str | Path,
    *,
    num_devices: int | None = None,
    loss_fn=None,
    optimizer=None,
    model_fn: Callable[[], Any] | None = None,
    source=None,
    progress: bool = True,
    async_checkpoints: bool = True,
    max_seconds: float | None = None,
    manage_host_memory: bool = False,
) -> TrainResult:
    """Trains ``config`` in ``workdir`` until step ``config.train.num_steps``.

    Args:
      config: the experiment; ``train.num_steps`` is the total, so a resumed run continues to it.
      workdir: checkpoints, config.json and metrics.jsonl go here; existing checkpoints resume.
      num_devices: size of the data mesh (default: every device).
      loss_fn, optimizer, model_fn, source: replace the objective, Adam, the HRModel built from
        ``config.model`` and the pair source of ``config.data`` (tests use small stand-ins).
      progress: show a tqdm bar (loss, steps per second) on stderr.
      max_seconds: a time budget for the steps (the step's compilation included): training
        stops after the step that exceeds it and checkpoints as at any exit.
      manage_host_memory: tune glibc's allocator for the process (``xla_options``: blocks of
        1 MiB and more mapped on their own, the compiler's freed heap returned before step 1).
        Process-wide, so off for library callers; ``hrjax train`` and ``hrjax demo`` turn it on.
    """
    import jax

    from hrjax import xla_options
    from hrjax.train import checkpoint as ckpt
    from hrjax.train import distributed as dist
    from hrjax.train.state import abstract_train_state, create_train_state, make_optimizer
    from hrjax.train.step import make_global_step, make_train_step

    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    warning = pretrained_warning(config)
    if warning and jax.process_index() == 0:
        print(f"hrjax train: WARNING: {warning}", file=sys.stderr, flush=True)
    mesh = dist.make_data_mesh(num_devices)
    check_host_callbacks(config, mesh)
    dist.check_batch_split(config.train.batch_size, mesh)
    optimizer = make_optimizer(config.optim) if optimizer is None else optimizer

    with contextlib.ExitStack() as stack:
        if jax.process_index() == 0:  # several hosts: process 0 speaks for the run
            from hrjax.train.workdir_lock import hold_workdir

            stack.enter_context(hold_workdir(workdir))
        checkpointer = ckpt.Checkpointer(
            workdir, keep=config.train.keep_checkpoints, async_save=async_checkpoints, remove_unfinished=True
        )
        stack.callback(checkpointer.close)
        if checkpointer.removed_unfinished:
            names = ", ".join(p.name for p in checkpointer.removed_unfinished)
            print(f"hrjax train: removed {len(checkpointer.removed_unfinished)} unfinished save(s) of an "
                  f"interrupted run in {checkpointer.directory}: {names}", file=sys.stderr, flush=True)
        resumed_from = checkpointer.latest_step()
        position = 0
        unreadable: list = []
        if resumed_from is None:
            graphdef, state = create_train_state(
                config, optimizer, model=None if model_fn is None else model_fn()
            )
            # A fresh state is computed on the host and replicated over the mesh.
            state = dist.replicate(jax.device_get(state), mesh)
        else:
            # Shapes only: the checkpoint provides every value (no initialisation to pay for).
            graphdef, template = abstract_train_state(config, optimizer, model_fn=model_fn)
            state, meta = checkpointer.restore_newest(template, config, sharding=dist.replicated(mesh))
            resumed_from = int(meta["step"])
            position = int(meta["data_position"])
            unreadable = [tuple(item) for item in meta.get("unreadable_examples", [])]
            if jax.process_index() == 0:
                print(f"resuming from step {resumed_from} ({checkpointer.directory})", file=sys.stderr)
                version_note = ckpt.code_version_warning(meta)
                if version_note:
                    print(f"hrjax train: WARNING: {version_note}", file=sys.stderr, flush=True)
                if unreadable:
                    print(f"hrjax train: {len(unreadable)} unreadable example(s) found before step {resumed_from} "
                          f"are skipped again (e.g. {unreadable[0][1]})", file=sys.stderr, flush=True)
        body = make_train_step(config, graphdef, loss_fn=loss_fn, optimizer=optimizer)
        global_step = make_global_step(body, mesh)
        ckpt.write_config(workdir, config)
        source = build_source(config, workdir) if source is None else source
        start = step = int(state.step)
        total = int(config.train.num_steps)
        metrics_log = stack.enter_context(
            MetricsLog(workdir, resume_step=start, enabled=jax.process_index() == 0)
        )
        last: dict[str, float] = {}
        evaluations: list[dict[str, float]] = []
        evaluator = make_evaluator(config, workdir) if jax.process_index() == 0 else None

        def evaluate(state, step: int) -> float:
            """Logs a held-out evaluation; returns the seconds it took (not training time)."""
            began = time.perf_counter()
            record = {"step": step, **evaluator(state)}
            evaluations.append(record)
            metrics_log.write(record)
            return time.perf_counter() - began

        if evaluator is not None and start == 0 and total > 0:
            evaluate(state, 0)  # the untrained model: where the curves start
        if start < total:
            from hrjax.data.pipeline import BatchIterator

            batches = stack.enter_context(
                BatchIterator(source, config.train.batch_size, seed=config.train.seed,
                              position=position, num_threads=config.data.num_threads,
                              flip=config.data.flip, shard=(jax.process_index(), jax.process_count()),
                              max_skipped=config.data.max_skipped, known_unreadable=unreadable)
            )
            guard = NonfiniteGuard(config)

            def save(state, step):
                checkpointer.save(state, data_position=position + step - start, config=config,
                                  unreadable_examples=sorted(batches.unreadable.items()))

            # Compile before the first step and return the compiler's freed heap to the OS
            # before that step runs, so the first step's peak is the step's own and not the
            # compiler's leftovers plus the step's; from then on, large blocks go back to the
            # OS when freed, so resident memory does not creep up from step to step.
            budget_start = time.perf_counter()
            deadline = None if max_seconds is None else budget_start + max_seconds
            pending = [dist.shard_batch(next(batches), mesh)]
            # data/skipped of a step counts up to its own batch, not the one fetched ahead
            skipped_by_step = [batches.skipped]
            if manage_host_memory:
                xla_options.map_large_allocations()
            global_step.lower(state, pending[0]).compile()  # the call below reuses it
            if manage_host_memory:
                xla_options.release_host_heap()
            bar = None
            if progress and jax.process_index() == 0:
                bar = stack.enter_context(_ProgressBar(start, total, max_seconds, budget_start))
            saved_step = start  # the start is a checkpoint, or reproducible from the seed
            finished = False
            try:
                tick, tick_step = time.perf_counter(), step
                data_wait = 0.0  # seconds the loop waited for the loader since the last log line
                while step < total and (deadline is None or time.perf_counter() < deadline):
                    batch, data_skipped = pending.pop(), skipped_by_step.pop()
                    state, metrics = global_step(state, batch)  # dispatched: runs while the
                    step += 1  # next batch is decoded, stacked and copied to the devices below
                    if step < total:
                        waited = time.perf_counter()
                        local = next(batches)
                        data_wait += time.perf_counter() - waited
                        pending.append(dist.shard_batch(local, mesh))
                        skipped_by_step.append(batches.skipped)
                    guard.push(step, metrics)  # checks the previous step's flag
                    if bar is not None:
                        bar.step(step)
                    out_of_time = deadline is not None and time.perf_counter() >= deadline
                    if step % config.train.log_every == 0 or step == total or out_of_time:
                        last = _host_metrics(metrics)
                        now = time.perf_counter()
                        rate = (step - tick_step) / max(now - tick, 1e-9)
                        wait_ms = 1e3 * data_wait / max(step - tick_step, 1)
                        tick, tick_step, data_wait = now, step, 0.0
                        metrics_log.write(_record(step, last, rate, wait_ms, data_skipped))
                        if bar is not None:
                            bar.set_postfix(_postfix(last, evaluations), refresh=False)
                    if evaluator is not None and (
                        step % config.train.eval_every == 0 or step == total or out_of_time
                    ):
                        eval_seconds = evaluate(state, step)
                        tick += eval_seconds  # the logged steps per second count training only
                        if bar is not None:
                            bar.pause(eval_seconds)
                        if deadline is not None and not out_of_time:
                            deadline += eval_seconds  # the time budget is for training
                        if bar is not None:
                            bar.set_postfix(_postfix(last, evaluations))
                    if step % config.train.checkpoint_every == 0:
                        save(state, step)
                        saved_step = step
                guard.flush()
                finished = True
            finally:
                # Nothing lost on a crash or Ctrl-C: the state of the last completed step is
                # saved (one batch per step, so the data position follows from the step).
                try:
                    if saved_step != step:
                        save(state, step)
                except Exception as err:
                    if finished:
                        raise
                    print(f"hrjax train: could not save a checkpoint at exit: {err}", file=sys.stderr)

    final_loss = last.get("loss", math.nan) if last else last_logged_loss(workdir)
    return TrainResult(state, graphdef, step, final_loss, last, workdir, resumed_from, evaluations)


class _ProgressBar:
    """tqdm over the steps, or over the time budget when there is one (a demo's step limit is
    only a bound, so a bar over it would show an ETA of days); the steps done are in the postfix."""

    def __init__(self, start: int, total: int, max_seconds: float | None, budget_start: float):
        from tqdm import tqdm

        self._timed = max_seconds is not None
        if self._timed:
            self._bar = tqdm(total=round(max_seconds), desc="train", unit="s", dynamic_ncols=True,
                             bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total} s [{elapsed}{postfix}]")
            self._clock = budget_start  # the budget includes the compilation
        else:
            self._bar = tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)
        self._postfix = {"step": str(start)}

    def step(self, step: int) -> None:
        if self._timed:
            now = time.perf_counter()
            self._bar.update(max(0.0, min(now - self._clock, self._bar.total - self._bar.n)))
            self._clock = now
            self._postfix["step"] = str(step)
            self._bar.set_postfix(self._postfix, refresh=False)
        else:
            self._bar.update(1)

    def pause(self, seconds: float) -> None:
        """Time spent outside the budget (a held-out evaluation) does not move the bar."""
        self._clock += seconds

    def set_postfix(self, postfix: dict, refresh: bool = True) -> None:
        if self._timed:
            postfix = {"step": self._postfix["step"], **postfix}
        self._postfix = postfix
        self._bar.set_postfix(postfix, refresh=refresh)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._bar.close()


def _postfix(metrics: Mapping[str, float], evaluations: list[dict[str, float]]) -> dict[str, str]:
    """The progress bar's numbers: the total loss, the unsupervised part (photometric + geometry +
    smoothness, which the augmentation's -w terms cannot hide) and the last held-out abs_rel."""
    postfix = {}
    if "loss" in metrics:
        postfix["loss"] = f"{metrics['loss']:.4f}"
    if "unsupervised" in metrics:
        postfix["unsup"] = f"{metrics['unsupervised']:.4f}"
    if evaluations and "eval/abs_rel" in evaluations[-1]:
        postfix["abs_rel"] = f"{evaluations[-1]['eval/abs_rel']:.3f}"
    if metrics.get("skipped"):
        postfix["skipped"] = str(int(metrics["skipped"]))
    return postfix
