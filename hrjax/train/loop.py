"""The training loop: data, mesh, step, and the periodic actions (log, evaluate, checkpoint).

``train(config, workdir)`` trains until ``config.train.num_steps`` completed steps. A work
directory with checkpoints resumes from the newest: parameters, BatchNorm statistics, optimiser
state, step, PRNG key and data position are restored, so k steps + resume + k steps give the
parameters of 2k straight steps bit for bit. A checkpoint is written every
``train.checkpoint_every`` steps and at exit, including Ctrl-C and exceptions.

Faults (docs/fault_tolerance.md): one process trains a work directory at a time (DIR/.lock);
a damaged newest checkpoint is reported and the next older one resumed; an unreadable frame is
skipped and counted (``data/skipped``, at most ``data.max_skipped``); a non-finite step changes
nothing and is counted (``train/skipped_steps``), ``train.max_nonfinite_in_a_row`` of them stop.

Time: one ``TrainClock`` that stands still during held-out evaluations; the time budget
(``max_seconds``), the logged steps per second, the progress bar and the time part of the
learning-rate schedule's budget fraction (``optim.schedule``, ``budget_time_fraction``) all read it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from hrjax import trace_cache, xla_options
from hrjax import workdir as workdir_files
from hrjax.augment.term import augment_start_step
from hrjax.config import Config, to_dict
from hrjax.data import build_source
from hrjax.data.pipeline import BatchIterator
from hrjax.data.synthetic.worlds import ensure_training_world
from hrjax.errors import HrjaxError
from hrjax.eval.heldout import HeldOutEvaluator, make_evaluator  # noqa: F401 -- HeldOutEvaluator's old path
from hrjax.model_factory import pretrained_warning
from hrjax.train import checkpoint as ckpt
from hrjax.train import distributed as dist
from hrjax.train.reporting import MetricsLog, ProgressBar, host_metrics, postfix, step_record
from hrjax.train.state import abstract_train_state, create_train_state, make_lr_scale, make_optimizer
from hrjax.train.step import make_global_step, make_train_step
from hrjax.train.workdir_lock import hold_workdir
from hrjax.workdir import METRICS_FILE, last_logged_loss  # noqa: F401 -- old paths

# The old names of what moved out of this module (kept for one release).
ensure_synthetic = ensure_training_world
check_host_callbacks = dist.check_telea_on_cpu_devices
_ProgressBar, _postfix, _record, _host_metrics = ProgressBar, postfix, step_record, host_metrics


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


class TrainClock:
    """Seconds of training: ``clock()`` reads wall time (``now``) that stands still while ``paused()``."""

    def __init__(self, now: Callable[[], float] = time.perf_counter):
        self._now = now
        self.start = now()
        self._paused = 0.0

    def __call__(self) -> float:
        return self._now() - self._paused

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        began = self._now()
        try:
            yield
        finally:
            self._paused += self._now() - began


def budget_time_fraction(elapsed: float, max_seconds: float | None) -> np.float32:
    """The time part of the schedule's budget fraction: ``elapsed / max_seconds`` clipped to
    [0, 1], 0 without a time budget (a float32, the step's input type, so it compiles once)."""
    if max_seconds is None:
        return np.float32(0.0)
    return np.float32(min(max(elapsed / max(max_seconds, 1e-9), 0.0), 1.0))


@dataclasses.dataclass(frozen=True)
class TimeBudget:
    """The time budget of one ``train`` call on its clock: ``seconds`` from ``start``, or none."""

    clock: TrainClock
    start: float
    seconds: float | None

    def spent(self) -> bool:
        return self.seconds is not None and self.clock() >= self.start + self.seconds

    def fraction(self) -> np.float32:
        return budget_time_fraction(self.clock() - self.start, self.seconds)


class StepDone(NamedTuple):
    """A finished step as the periodic actions see it."""

    state: Any
    step: int
    metrics: Mapping[str, Any]  # the step's metrics, still on the devices
    data_skipped: int  # unreadable examples skipped up to this step's batch


@dataclasses.dataclass(frozen=True)
class Every:
    """``action(done)`` after every ``steps``-th step and, with ``at_end``, after the last one
    (step ``train.num_steps``, or the one that used up the time budget)."""

    steps: int
    action: Callable[[StepDone], None]
    at_end: bool = False

    def due(self, step: int, last: bool) -> bool:
        return step % self.steps == 0 or (self.at_end and last)


class NonfiniteGuard:
    """Counts the non-finite (skipped) steps in a row; more than the config allows stop the run.

    The loop hands it each step's metrics and reads the previous step's flag, which is done by
    then, so the check does not wait for the step just dispatched.
    """

    def __init__(self, config: Config, in_a_row: int = 0):
        self.limit = int(config.train.max_nonfinite_in_a_row)
        self.learning_rate = config.optim.learning_rate
        self.in_a_row = in_a_row  # a resumed run continues the count its checkpoint recorded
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
            raise HrjaxError(
                f"steps {step - self.in_a_row + 1}-{step}: {self.in_a_row} steps in a row had a non-finite loss "
                f"or gradient and changed nothing ({int(np.asarray(metrics['skipped']))} in all; "
                f"train.max_nonfinite_in_a_row={self.limit}); likely causes: a learning rate too high "
                f"(optim.learning_rate={self.learning_rate:g}) or bad data (NaN or infinite pixels, a "
                "degenerate intrinsics matrix)")


class StepLogger:
    """The log action: a metrics.jsonl line with the steps per second of training and the time
    the loop waited for the loader (``waited``) since the previous line."""

    def __init__(self, metrics_log: MetricsLog, clock: TrainClock, step: int, bar: ProgressBar | None,
                 evaluations: list[dict[str, float]]):
        self.metrics_log, self.clock, self.bar, self.evaluations = metrics_log, clock, bar, evaluations
        self.tick, self.tick_step, self.data_wait = clock(), step, 0.0
        self.last: dict[str, float] = {}

    def waited(self, seconds: float) -> None:
        self.data_wait += seconds

    def __call__(self, done: StepDone) -> None:
        self.last = host_metrics(done.metrics)
        now = self.clock()
        steps = done.step - self.tick_step
        rate = steps / max(now - self.tick, 1e-9)
        wait_ms = 1e3 * self.data_wait / max(steps, 1)
        self.tick, self.tick_step, self.data_wait = now, done.step, 0.0
        self.metrics_log.write(step_record(done.step, self.last, rate, wait_ms, done.data_skipped))
        if self.bar is not None:
            self.bar.set_postfix(postfix(self.last, self.evaluations), refresh=False)


class Evaluation:
    """The evaluate action: a held-out evaluation logged to metrics.jsonl, on the paused clock."""

    def __init__(self, evaluator: HeldOutEvaluator, metrics_log: MetricsLog, clock: TrainClock):
        self.evaluator, self.metrics_log, self.clock = evaluator, metrics_log, clock
        self.records: list[dict[str, float]] = []

    def __call__(self, done: StepDone) -> None:
        with self.clock.paused():  # not training time
            record = {"step": done.step, **self.evaluator(done.state)}
            self.records.append(record)
            self.metrics_log.write(record)


class Saver:
    """The checkpoint action, and the save at exit of a step not saved yet."""

    def __init__(self, checkpointer: ckpt.Checkpointer, config: Config, batches: BatchIterator,
                 position: int, start: int, guard: NonfiniteGuard):
        self.checkpointer, self.config, self.batches = checkpointer, config, batches
        self.position, self.start, self.guard = position, start, guard
        self.saved_step = start  # the start is a checkpoint, or reproducible from the seed

    def save(self, state, step: int) -> None:
        # The count of non-finite steps in a row up to this step (the save waits for the step
        # anyway), so that a resume stops where a straight run would.
        self.guard.flush()
        # One batch per step, so the data position follows from the step.
        self.checkpointer.save(state, data_position=self.position + step - self.start, config=self.config,
                               unreadable_examples=sorted(self.batches.unreadable.items()),
                               nonfinite_in_a_row=self.guard.in_a_row)
        self.saved_step = step

    def __call__(self, done: StepDone) -> None:
        self.save(done.state, done.step)


class _Begun(NamedTuple):
    graphdef: Any
    state: Any
    resumed_from: int | None
    position: int  # batches the data stream had produced
    unreadable: list  # [(source index, reason)] skipped before
    nonfinite_in_a_row: int  # non-finite steps in a row up to the start


def _begin(config: Config, optimizer, model_fn, checkpointer: ckpt.Checkpointer, mesh, chief: bool) -> _Begun:
    """A fresh train state replicated over the mesh, or the newest checkpoint's."""
    if checkpointer.latest_step() is None:
        graphdef, state = create_train_state(config, optimizer, model=None if model_fn is None else model_fn())
        # A fresh state is computed on the host and replicated over the mesh.
        return _Begun(graphdef, dist.replicate(jax.device_get(state), mesh), None, 0, [], 0)
    # Shapes only: the checkpoint provides every value (no initialisation to pay for).
    graphdef, template = abstract_train_state(config, optimizer, model_fn=model_fn)
    state, meta = checkpointer.restore_newest(template, config, sharding=dist.replicated(mesh))
    resumed_from = int(meta["step"])
    unreadable = [tuple(item) for item in meta.get("unreadable_examples", [])]
    if chief:
        print(f"resuming from step {resumed_from} ({checkpointer.directory})", file=sys.stderr)
        version_note = ckpt.code_version_warning(meta)
        if version_note:
            print(f"hrjax train: WARNING: {version_note}", file=sys.stderr, flush=True)
        if unreadable:
            print(f"hrjax train: {len(unreadable)} unreadable example(s) found before step {resumed_from} "
                  f"are skipped again (e.g. {unreadable[0][1]})", file=sys.stderr, flush=True)
    return _Begun(graphdef, state, resumed_from, int(meta["data_position"]), unreadable,
                  int(meta.get("nonfinite_in_a_row", 0)))


def _open_checkpointer(workdir: Path, config: Config, async_save: bool) -> ckpt.Checkpointer:
    checkpointer = ckpt.Checkpointer(workdir, keep=config.train.keep_checkpoints, async_save=async_save,
                                     remove_unfinished=True)
    if checkpointer.removed_unfinished:
        names = ", ".join(p.name for p in checkpointer.removed_unfinished)
        print(f"hrjax train: removed {len(checkpointer.removed_unfinished)} unfinished save(s) of an "
              f"interrupted run in {checkpointer.directory}: {names}", file=sys.stderr, flush=True)
    return checkpointer


class _Steps:
    """Runs steps until ``total`` or until the time budget is spent, fetching each batch while the
    step before runs; ``state`` and ``step`` are always those of the last completed step."""

    def __init__(self, state, step: int, global_step, batches: BatchIterator, mesh, guard: NonfiniteGuard):
        self.state, self.step = state, step
        self.global_step, self.batches, self.mesh, self.guard = global_step, batches, mesh, guard
        self.pending = [dist.shard_batch(next(batches), mesh)]
        # data/skipped of a step counts up to its own batch, not the one fetched ahead
        self.skipped_by_step = [batches.skipped]

    def compile(self, manage_host_memory: bool) -> None:
        """Compiles the step before the first one runs, returning the compiler's freed heap to
        the OS before it does, so the first step's peak is the step's own and not the
        compiler's leftovers plus the step's; from then on, large blocks go back to the OS when
        freed, so resident memory does not creep up from step to step."""
        if manage_host_memory:
            xla_options.map_large_allocations()
        self.global_step.lower(self.state, self.pending[0], np.float32(0.0)).compile()  # the calls below reuse it
        if manage_host_memory:
            xla_options.release_host_heap()

    def run(self, total: int, budget: TimeBudget, actions: list[Every], logger: StepLogger,
            bar: ProgressBar | None) -> None:
        while self.step < total and not budget.spent():
            batch, data_skipped = self.pending.pop(), self.skipped_by_step.pop()
            # dispatched: runs while the next batch is decoded and copied below
            state, metrics = self.global_step(self.state, batch, budget.fraction())
            self.state, self.step = state, self.step + 1
            if self.step < total:
                waited = time.perf_counter()
                local = next(self.batches)
                logger.waited(time.perf_counter() - waited)
                self.pending.append(dist.shard_batch(local, self.mesh))
                self.skipped_by_step.append(self.batches.skipped)
            self.guard.push(self.step, metrics)  # checks the previous step's flag
            if bar is not None:
                bar.step(self.step)
            last = self.step == total or budget.spent()
            done = StepDone(self.state, self.step, metrics, data_skipped)
            for every in actions:
                if every.due(self.step, last):
                    every.action(done)
        self.guard.flush()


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
    async_checkpoints: bool | None = None,
    max_seconds: float | None = None,
    manage_host_memory: bool = False,
    clock: TrainClock | None = None,
) -> TrainResult:
    """Trains ``config`` in ``workdir`` until step ``config.train.num_steps``.

    Args:
      config: the experiment; ``train.num_steps`` is the total, so a resumed run continues to it.
      workdir: checkpoints, config.json and metrics.jsonl go here; existing checkpoints resume.
      num_devices: size of the data mesh (default: every device).
      loss_fn, optimizer, model_fn, source: replace the objective, Adam, the HRModel built from
        ``config.model`` and the pair source of ``config.data`` (tests use small stand-ins).
      progress: show a tqdm bar (loss, steps per second) on stderr.
      async_checkpoints: overrides ``train.async_checkpoints``.
      max_seconds: a time budget for the steps (the step's compilation included, held-out
        evaluations not): training stops after the step that exceeds it and checkpoints as at
        any exit. The learning-rate schedule (``optim.schedule``) anneals over the larger of the
        steps' and this budget's elapsed fractions; a resumed call starts a budget of its own.
      manage_host_memory: tune glibc's allocator for the process (``xla_options``: blocks of
        1 MiB and more mapped on their own, the compiler's freed heap returned before step 1).
        Process-wide, so off for library callers; ``hrjax train`` and ``hrjax demo`` turn it on.
      clock: the training clock (default: a ``TrainClock`` on ``time.perf_counter``).
    """
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    chief = jax.process_index() == 0  # several hosts: process 0 speaks for the run
    warning = pretrained_warning(config)
    if warning and chief:
        print(f"hrjax train: WARNING: {warning}", file=sys.stderr, flush=True)
    mesh = dist.make_data_mesh(num_devices)
    dist.check_telea_on_cpu_devices(config, mesh)
    dist.check_batch_split(config.train.batch_size, mesh)
    stand_ins = loss_fn is not None or optimizer is not None or model_fn is not None
    optimizer = make_optimizer(config.optim) if optimizer is None else optimizer
    total = int(config.train.num_steps)

    with contextlib.ExitStack() as stack:
        if chief:
            stack.enter_context(hold_workdir(workdir))
        checkpointer = _open_checkpointer(
            workdir, config, config.train.async_checkpoints if async_checkpoints is None else async_checkpoints)
        stack.callback(checkpointer.close)
        begun = _begin(config, optimizer, model_fn, checkpointer, mesh, chief)
        global_step = make_global_step(make_train_step(config, begun.graphdef, loss_fn=loss_fn,
                                                       optimizer=optimizer), mesh,
                                       lr_scale=make_lr_scale(config))
        if not stand_ins:  # the step is a function of the config alone: its trace can be kept
            platform = mesh.devices.flat[0].platform
            global_step = trace_cache.cached_step(
                global_step, identity={"role": "hrjax.train.loop.train", "config": step_identity(config)},
                platform=platform, jit=lambda fun: xla_options.jit(fun, platform=platform))
        if chief:
            workdir_files.write_config(workdir, config)
        source = build_source(config, workdir) if source is None else source
        start = int(begun.state.step)
        metrics_log = stack.enter_context(MetricsLog(workdir, resume_step=start, enabled=chief))
        evaluator = make_evaluator(config, workdir) if chief else None
        clock = TrainClock() if clock is None else clock
        evaluation = None if evaluator is None else Evaluation(evaluator, metrics_log, clock)
        if evaluation is not None and start == 0 and total > 0:
            evaluation(StepDone(begun.state, 0, {}, 0))  # the untrained model: where the curves start
        state, step, last = begun.state, start, {}
        if start < total:
            batches = stack.enter_context(
                BatchIterator(source, config.train.batch_size, seed=config.train.seed,
                              position=begun.position, num_threads=config.data.num_threads,
                              flip=config.data.flip, shard=(jax.process_index(), jax.process_count()),
                              max_skipped=config.data.max_skipped, known_unreadable=begun.unreadable,
                              exchange=(dist.unreadable_exchange(config.data.max_skipped + 1)
                                        if jax.process_count() > 1 else None))
            )
            guard = NonfiniteGuard(config, begun.nonfinite_in_a_row)
            state, step, last = _run_steps(
                config, begun, global_step, batches, mesh, clock, metrics_log, evaluation,
                Saver(checkpointer, config, batches, begun.position, start, guard), stack,
                progress=progress and chief, max_seconds=max_seconds, manage_host_memory=manage_host_memory,
            )

    final_loss = last.get("loss", math.nan) if last else last_logged_loss(workdir)
    return TrainResult(state, graphdef=begun.graphdef, step=step, final_loss=final_loss, metrics=last,
                       workdir=workdir, resumed_from=begun.resumed_from,
                       evaluations=[] if evaluation is None else evaluation.records)


# Config fields that only the loop reads (paths, logging, checkpoints, the held-out drive): a
# run that differs in them alone traces the same step.
_LOOP_ONLY_FIELDS = {
    "": ("name", "description"),
    "data": ("root", "split_file", "sequences", "intrinsics_file", "num_threads", "synthetic_sequences",
             "synthetic_frames", "synthetic_seed", "eval_frames", "eval_sequence", "eval_split_file",
             "eval_gt_depths", "max_skipped"),
    "train": ("log_every", "eval_every", "checkpoint_every", "async_checkpoints", "keep_checkpoints"),
}


def step_identity(config: Config) -> dict:
    """``config`` as a dict without the fields that only the loop reads (the trace cache's key).

    ``train.num_steps`` reaches the step in two places only: the augmentation's first step
    (``augment_start_step``) and the length of a schedule other than "constant". The identity
    holds those instead, so a resume to more steps, or a run of another length, traces the same
    step (tests/test_trace_cache.py compares the two traces' jaxprs).
    """
    identity = to_dict(config)
    for section, names in _LOOP_ONLY_FIELDS.items():
        fields = identity[section] if section else identity
        for name in names:
            fields.pop(name)
    identity["train"].pop("num_steps")
    identity["augment"]["first_step"] = augment_start_step(config)
    if config.optim.schedule != "constant":
        identity["optim"]["schedule_steps"] = config.train.num_steps
    return identity


def _run_steps(config: Config, begun: _Begun, global_step, batches: BatchIterator, mesh, clock: TrainClock,
               metrics_log: MetricsLog, evaluation: Evaluation | None, saver: Saver,
               stack: contextlib.ExitStack, *, progress: bool, max_seconds: float | None,
               manage_host_memory: bool) -> tuple[Any, int, dict[str, float]]:
    """(state, step, last logged metrics) after the steps of ``train``: the periodic actions on
    the clock, and a checkpoint of the last completed step at any exit. The progress bar is
    closed with ``stack``."""
    start, total = int(begun.state.step), int(config.train.num_steps)
    budget_start = clock()  # the budget includes the compilation
    budget = TimeBudget(clock, budget_start, max_seconds)
    # Several hosts: met before the first collective (the first batch's exchange of unreadable
    # frames) and again before the first step, whatever the chief evaluated or the compilers took.
    dist.wait_for_hosts(f"hrjax/first-batch@{start}")
    steps = _Steps(begun.state, start, global_step, batches, mesh, saver.guard)
    steps.compile(manage_host_memory)
    dist.wait_for_hosts(f"hrjax/step-compiled@{start}")
    bar = stack.enter_context(ProgressBar(start, total, max_seconds, budget_start, clock=clock)) if progress else None
    evaluations = [] if evaluation is None else evaluation.records
    logger = StepLogger(metrics_log, clock, start, bar, evaluations)
    actions = [Every(config.train.log_every, logger, at_end=True)]
    if evaluation is not None:
        actions.append(Every(config.train.eval_every, evaluation, at_end=True))
        if bar is not None:
            def show(done: StepDone) -> None:
                bar.set_postfix(postfix(logger.last, evaluations))

            actions.append(Every(config.train.eval_every, show, at_end=True))
    actions.append(Every(config.train.checkpoint_every, saver))
    finished = False
    try:
        steps.run(total, budget, actions, logger, bar)
        finished = True
    finally:
        # Nothing lost on a crash or Ctrl-C: the state of the last completed step is saved.
        try:
            if saver.saved_step != steps.step:
                saver.save(steps.state, steps.step)
        except Exception as err:
            if finished:
                raise
            print(f"hrjax train: could not save a checkpoint at exit: {err}", file=sys.stderr)
    return steps.state, steps.step, logger.last
