"""Orbax checkpoints of the train state in a work directory (all checkpoint code lives here).

A checkpoint in a work directory (``hrjax.workdir`` has the whole layout):
```
DIR/checkpoints/<step>/state the TrainState as a flat dict {"params.depth_net...": array}
DIR/checkpoints/<step>/meta  JSON: step, data_position, config, structure {key: [shape, dtype]},
                             code_version {hrjax, git}, unreadable_examples [[index, reason]],
                             nonfinite_in_a_row
```
The flat, dotted keys make a checkpoint readable without hrjax and let a restore compare the
stored structure with the config's before touching any array, so a checkpoint of another model
is a one-line HrjaxError (naming the work directory and what differs), not an Orbax traceback.

A damaged checkpoint (a truncated or missing file, unreadable metadata) does not end a resume:
``restore_newest`` reports it in one line, moves it to DIR/damaged_checkpoints/ (kept for
inspection, out of Orbax's count) and restores the next older one. The temporary folders of
saves a killed process never finished are removed when a writable Checkpointer opens.
"""

from __future__ import annotations

import functools
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from hrjax import __version__, workdir as workdir_files
from hrjax.config import Config, to_dict
from hrjax.errors import HrjaxError
from hrjax.model_factory import build_model, without_pretrained
from hrjax.train.state import abstract_train_state, merge_model
from hrjax.workdir import CHECKPOINT_DIR, CONFIG_FILE, DAMAGED_DIR, write_atomically  # noqa: F401 -- old paths
from hrjax.workdir import read_config_json as read_workdir_config  # noqa: F401 -- the old name

FORMAT_VERSION = 1
TMP_MARKER = ".orbax-checkpoint-tmp"  # Orbax names a save in progress <step>.orbax-checkpoint-tmp-<n>


@functools.cache
def code_version() -> dict[str, str | None]:
    """{"hrjax": package version, "git": commit of the source tree or None}: what wrote a
    checkpoint. Asked of git once per process (milliseconds; None without git or a checkout)."""
    commit = None
    try:
        result = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                                capture_output=True, text=True, timeout=5)
        if result.returncode == 0:
            commit = result.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        pass
    return {"hrjax": __version__, "git": commit}


def code_version_warning(meta: Mapping) -> str | None:
    """A one-line note when the checkpoint was written by another hrjax version or commit."""
    saved = meta.get("code_version")
    current = code_version()
    if not isinstance(saved, Mapping):
        return f"checkpoint {meta.get('step')} was written by an hrjax that did not record its version"
    if saved.get("hrjax") == current["hrjax"] and saved.get("git") == current["git"]:
        return None

    def describe(version: Mapping) -> str:
        commit = version.get("git")
        return f"hrjax {version.get('hrjax')}" + (f" (git {commit[:12]})" if commit else "")

    return (f"checkpoint {meta.get('step')} was written by {describe(saved)}, this is {describe(current)}: "
            "resuming, but the numbers may not continue the same way")


def remove_unfinished_saves(directory: Path) -> list[Path]:
    """Removes the temporary folders of saves that never finished (a killed process); returns them."""
    if not directory.is_dir():
        return []
    unfinished = sorted(p for p in directory.iterdir() if TMP_MARKER in p.name)
    for path in unfinished:
        shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
    return unfinished


def _key_name(entry) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def flatten_state(tree) -> dict[str, Any]:
    """{dotted path: leaf} of any pytree (a TrainState gives "params.depth_net....value" keys)."""
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    flat = {".".join(_key_name(e) for e in path): leaf for path, leaf in leaves}
    if len(flat) != len(leaves):
        raise HrjaxError("checkpoint: two leaves of the train state have the same path name")
    return flat


def unflatten_state(template, flat: Mapping[str, Any]):
    """The inverse of ``flatten_state`` with the structure of ``template``."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    names = [".".join(_key_name(e) for e in path) for path, _ in leaves]
    return jax.tree_util.tree_unflatten(treedef, [flat[name] for name in names])


def structure(tree) -> dict[str, list]:
    """{dotted path: [shape, dtype name]}: what must agree between a checkpoint and a config."""
    return {
        name: [list(np.shape(leaf)), np.dtype(leaf.dtype).name] for name, leaf in flatten_state(tree).items()
    }


def write_config(workdir: str | Path, config: Config) -> Path:
    """``hrjax.workdir.write_config`` on process 0 (several hosts share one work directory)."""
    if jax.process_index() == 0:
        return workdir_files.write_config(workdir, config)
    return Path(workdir) / CONFIG_FILE


def _differences(saved: Mapping, current: Mapping, prefix: str) -> list[str]:
    out = []
    for key in sorted(set(saved) | set(current)):
        a, b = saved.get(key, "<absent>"), current.get(key, "<absent>")
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b and not (isinstance(a, list) and isinstance(b, (list, tuple)) and list(a) == list(b)):
            out.append(f"{prefix}{key} is {a!r} in the checkpoint, {b!r} in the config")
    return out


class Checkpointer:
    """Saves and restores TrainStates under DIR/checkpoints, keeping the newest ``keep``.

    Saves are asynchronous (Orbax copies the arrays to the host, then writes on a thread);
    ``close()`` waits for the last one.
    """

    def __init__(self, workdir: str | Path, *, keep: int | None = None, async_save: bool = True,
                 read_only: bool = False, remove_unfinished: bool = False):
        self.workdir = Path(workdir).absolute()
        self.directory = self.workdir / CHECKPOINT_DIR
        if read_only and not self.directory.is_dir():
            raise HrjaxError(f"work directory {self.workdir}: no checkpoints (no {self.directory})")
        self.removed_unfinished: list[Path] = []
        if remove_unfinished and not read_only and jax.process_index() == 0:
            # Only for the work directory's writer (it holds DIR/.lock): a reader such as
            # hrjax predict must not remove a live trainer's save in progress.
            self.removed_unfinished = remove_unfinished_saves(self.directory)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=not read_only, read_only=read_only,
            enable_async_checkpointing=async_save,
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def all_steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, state, *, data_position: int, config: Config, unreadable_examples=(),
             nonfinite_in_a_row: int = 0) -> bool:
        """Saves ``state`` at ``int(state.step)``; returns False when that step is already saved.

        ``unreadable_examples``: [(source index, reason)] the data stream skipped so far, so a
        resume skips (and counts) the same ones; ``nonfinite_in_a_row``: the non-finite steps in
        a row that end at this step, so a resume counts on from them."""
        step = int(state.step)
        if step in self._manager.all_steps():
            return False
        flat = flatten_state(state)
        meta = {
            "format_version": FORMAT_VERSION,
            "step": step,
            "data_position": int(data_position),
            "config": to_dict(config),
            "structure": structure(state),
            "code_version": code_version(),
            "unreadable_examples": [[int(i), str(reason)] for i, reason in unreadable_examples],
            "nonfinite_in_a_row": int(nonfinite_in_a_row),
        }
        self._manager.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(flat), meta=ocp.args.JsonSave(meta)),
        )
        return True

    def read_meta(self, step: int | None = None) -> dict:
        """The JSON metadata of a checkpoint (the newest by default)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise HrjaxError(f"work directory {self.workdir}: no checkpoint in {self.directory}")
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        except Exception as err:  # a foreign or damaged directory: say where
            raise HrjaxError(
                f"work directory {self.workdir}: checkpoint {step} has no readable hrjax metadata "
                f"({type(err).__name__})"
            ) from err
        meta = restored["meta"]
        if not isinstance(meta, dict) or "structure" not in meta:
            raise HrjaxError(f"work directory {self.workdir}: checkpoint {step} is not an hrjax checkpoint")
        return meta

    def check_compatible(self, template, config: Config, meta: Mapping) -> None:
        """Raises HrjaxError naming what differs when the checkpoint cannot fill ``template``."""
        saved = meta["structure"]
        wanted = structure(template)
        if saved == wanted:
            return
        missing = sorted(set(wanted) - set(saved))
        extra = sorted(set(saved) - set(wanted))
        reshaped = sorted(k for k in set(saved) & set(wanted) if saved[k] != wanted[k])
        what = _differences(meta.get("config", {}).get("model", {}), to_dict(config)["model"], "model.")
        parts = []
        if missing:
            parts.append(f"{len(missing)} arrays missing (e.g. {missing[0]})")
        if extra:
            parts.append(f"{len(extra)} unexpected (e.g. {extra[0]})")
        if reshaped:
            k = reshaped[0]
            parts.append(f"{len(reshaped)} of another shape (e.g. {k}: {saved[k]} vs {wanted[k]})")
        raise HrjaxError(
            f"work directory {self.workdir}: checkpoint {meta['step']} does not match the config"
            + (f" ({'; '.join(what)})" if what else "")
            + f": {', '.join(parts)}; use another --workdir or the checkpoint's config "
            f"({self.workdir / CONFIG_FILE})"
        )

    def restore(self, template, config: Config, *, step: int | None = None, sharding=None):
        """(state, meta) of a checkpoint (the newest by default), with ``template``'s structure.

        ``template`` is a state of arrays or jax.ShapeDtypeStruct (e.g. ``abstract_train_state``);
        ``sharding`` places every restored array (default: the template's, else one device).
        """
        meta = self.read_meta(step)
        self.check_compatible(template, config, meta)
        return self._restore_arrays(template, meta, sharding)

    def _restore_arrays(self, template, meta: Mapping, sharding):
        """(state, meta) of the checkpoint ``meta`` describes, already checked against ``template``."""

        def target(leaf):
            leaf_sharding = sharding if sharding is not None else getattr(leaf, "sharding", None)
            if leaf_sharding is None:
                leaf_sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
            return jax.ShapeDtypeStruct(np.shape(leaf), leaf.dtype, sharding=leaf_sharding)

        abstract = {name: target(leaf) for name, leaf in flatten_state(template).items()}
        restored = self._manager.restore(
            meta["step"],
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        return unflatten_state(template, restored["state"]), restored["meta"]

    def restore_newest(self, template, config: Config, *, sharding=None, log=None, set_aside: bool = True):
        """(state, meta) of the newest checkpoint that restores, older ones tried in turn.

        A checkpoint that does not restore (a truncated or missing file, unreadable metadata,
        arrays that do not match its own record) is reported through ``log`` in one line and,
        with ``set_aside`` (the trainer), moved to DIR/damaged_checkpoints/, so that the run
        saves that step again and the kept count holds; a reader (``hrjax predict``) leaves the
        folder as it is. A checkpoint of another model (``check_compatible``) is the user's
        error and is raised at once. When none restores: HrjaxError listing what was tried.
        """
        log = log or (lambda line: print(f"hrjax train: {line}", file=sys.stderr, flush=True))
        tried = []
        for step in sorted(self.all_steps(), reverse=True):
            try:
                return self._restore_checked(template, config, step, sharding)
            except _Incompatible as err:
                raise err.error from None
            except Exception as err:  # Orbax raises many types for a damaged folder
                reason = _reason(err)
                tried.append(f"{step} ({reason})")
                log(f"checkpoint {step} does not restore ({reason}); trying the next older one")
                if set_aside:
                    self._set_aside(step)
        where = f"; the damaged ones are in {self.workdir / DAMAGED_DIR}" if set_aside else ""
        raise HrjaxError(f"work directory {self.workdir}: no checkpoint restores (tried {'; '.join(tried)}){where}")

    def _restore_checked(self, template, config: Config, step: int, sharding):
        meta = self.read_meta(step)
        try:
            self.check_compatible(template, config, meta)
        except HrjaxError as err:
            raise _Incompatible(err) from None
        return self._restore_arrays(template, meta, sharding)

    def _set_aside(self, step: int) -> None:
        """Moves a damaged checkpoint out of the managed folder (kept for inspection)."""
        if jax.process_index() == 0:
            damaged = self.workdir / DAMAGED_DIR
            damaged.mkdir(exist_ok=True)
            target = damaged / str(step)
            suffix = 1
            while target.exists():
                target = damaged / f"{step}.{suffix}"
                suffix += 1
            os.replace(self.directory / str(step), target)
        if jax.process_count() > 1:  # every host must stop listing it before the next save
            ocp.multihost.sync_global_processes(f"hrjax_set_aside_{step}")
        self._manager.reload()

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()

    def __enter__(self) -> "Checkpointer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Incompatible(Exception):
    """A checkpoint of another model: not damage, so no older checkpoint is tried."""

    def __init__(self, error: HrjaxError):
        super().__init__(str(error))
        self.error = error


def _reason(err: BaseException) -> str:
    """Why a checkpoint did not restore, in a few words (our own errors without their prefix)."""
    if isinstance(err, HrjaxError):
        text = str(err).split(": ", 1)[-1]
        if err.__cause__ is None:
            return text
        text = re.sub(r"^checkpoint \d+ (has )?| \(\w+\)$", "", text)  # the step and the type are said anyway
        return f"{text}: {_one_line(err.__cause__)}"
    return _one_line(err)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    if len(text) > 160:
        text = text[:157] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def load_model(workdir: str | Path, *, step: int | None = None):
    """(model, config, step): the HRModel of a work directory's checkpoint (the newest by
    default), in eval mode, on one device, with the config stored in that checkpoint."""
    checkpointer = Checkpointer(workdir, read_only=True)
    try:
        meta = checkpointer.read_meta(step)
        config = workdir_files.config_from_json(meta["config"], checkpointer.directory / str(meta["step"]))
        model_config = without_pretrained(config.model)
        graphdef, template = abstract_train_state(
            config, model_fn=lambda: build_model(model_config, axis_name=None)
        )
        state, meta = checkpointer.restore(template, config, step=meta["step"])
    finally:
        checkpointer.close()
    model = merge_model(graphdef, state)
    model.eval()
    return model, config, int(meta["step"])
