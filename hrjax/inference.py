"""Running a trained model: load a work directory's newest checkpoint, predict depth and poses.

    predictor = load_predictor("runs/demo")            # config from DIR/config.json
    depth = predictor.predict_depth(images)             # (B, H, W), finest scale, 1 / disparity
    T_ref_from_tgt = predictor.predict_poses(target, reference, K)   # (B, 4, 4), whole chain
    result = predict_sequence(predictor, reader)        # every frame of a FrameReader + trajectory

Images are resized to the config's ``data.height`` x ``data.width`` by the frame readers; the
predictor itself takes (B, H, W, 3) float32 in [0, 1] at that size. Batches are padded to a
fixed size, so each function compiles once. Monocular depth and translation are up to scale.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Iterator
from pathlib import Path

import jax
import numpy as np
from flax import nnx
from tqdm import tqdm

from hrjax.config import Config
from hrjax.errors import HrjaxError
from hrjax.eval.odometry import chain_relative_poses
from hrjax.predictor import Predictor, fresh_model, fresh_predictor, jax_structure  # noqa: F401 -- old paths
from hrjax.train.checkpoint import Checkpointer
from hrjax.train.state import abstract_train_state
from hrjax.workdir import CHECKPOINT_DIR
from hrjax.workdir import read_config as read_run_config  # the old name


def load_predictor(workdir: str | Path, *, step: int | None = None, batch_size: int = 4,
                   config: Config | None = None) -> Predictor:
    """The model of a work directory's newest checkpoint (or ``step``), in eval mode.

    The config comes from DIR/config.json unless given; a checkpoint whose arrays do not match
    that config's model is an HrjaxError naming the work directory and what differs. A newest
    checkpoint that does not restore is reported on stderr and the next older one used (the
    folder is left as it is: a trainer may own it); an explicit ``step`` has no fallback.
    """
    workdir = Path(workdir).absolute()
    config = read_run_config(workdir) if config is None else config
    if not (workdir / CHECKPOINT_DIR).is_dir():
        raise HrjaxError(f"{workdir}: no {CHECKPOINT_DIR}/ folder (train first: hrjax train --workdir {workdir})")
    checkpointer = Checkpointer(workdir, keep=max(1, config.train.keep_checkpoints), async_save=False)
    try:
        if checkpointer.latest_step() is None:
            raise HrjaxError(f"{workdir}: no checkpoint in {workdir / CHECKPOINT_DIR}")
        if step is not None and step not in checkpointer.all_steps():
            raise HrjaxError(
                f"{workdir}: no checkpoint at step {step} (have {', '.join(map(str, checkpointer.all_steps()))})"
            )
        _, template = abstract_train_state(config)
        if step is None:
            state, meta = checkpointer.restore_newest(
                template, config, set_aside=False,
                log=lambda line: print(f"hrjax: {line}", file=sys.stderr, flush=True))
        else:
            state, meta = checkpointer.restore(template, config, step=step)
    finally:
        checkpointer.close()
    # Eval-mode BatchNorm uses the running statistics: no collective axis is needed here.
    graphdef, _, _ = nnx.split(nnx.eval_shape(lambda: fresh_model(config, 0)), nnx.Param, nnx.BatchStat)
    model = nnx.merge(graphdef, jax.device_get(state.params), jax.device_get(state.batch_stats))
    return Predictor(config, model, int(meta["step"]), workdir, batch_size)


@dataclasses.dataclass
class SequencePrediction:
    """depths (N, H, W) float32 (None when not kept); T_ref_from_tgt (N-1, 4, 4) of the pairs
    (t, t+1); poses (N, 4, 4) camera-to-world chained from frame 0 (identity). With frames left
    out as unreadable, the pairs are those of consecutive frames read (a gap is bridged)."""

    depths: np.ndarray | None
    T_ref_from_tgt: np.ndarray
    poses: np.ndarray
    frame_indices: np.ndarray | None = None  # (N,) the frames read (others were unreadable)


def iterate_sequence(predictor: Predictor, reader, *, limit: int | None = None, on_unreadable=None
                     ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Yields (frame indices (b,), images (b, H, W, 3), depths (b, H, W), T_ref_from_tgt (b, 4, 4))
    per batch of consecutive frames; the motion of frame i is T_{i-1 <- i} (identity for frame 0).

    ``on_unreadable(index, error)``: frames that cannot be read are reported and left out (the
    motion across the gap is that of the frames on either side); without it they raise.
    """
    total = len(reader) if limit is None else min(int(limit), len(reader))
    previous = None
    options = {} if on_unreadable is None else {"on_unreadable": on_unreadable}
    for images, K, indices in reader.batches(predictor.batch_size, **options):
        keep = indices < total
        if not keep.any():
            break
        images, K, indices = images[keep], K[keep], indices[keep]
        depths = predictor.predict_depth(images)
        motions = np.tile(np.eye(4, dtype=np.float32), (len(images), 1, 1))
        references = np.concatenate([previous[None], images[:-1]]) if previous is not None else images[:-1]
        targets = images if previous is not None else images[1:]
        target_K = K if previous is not None else K[1:]
        if len(targets):
            motions[len(images) - len(targets):] = predictor.predict_poses(targets, references, target_K)
        previous = images[-1]
        yield indices, images, depths, motions


def predict_sequence(predictor: Predictor, reader, *, keep_depths: bool = True, limit: int | None = None,
                     progress: bool = False, on_batch=None, on_unreadable=None) -> SequencePrediction:
    """Depth of every frame and the trajectory chained from the consecutive pairs (t, t+1).

    ``on_batch(indices, depths)``, when given, sees every batch's frame indices and depths as
    they come (e.g. to write them to disk without keeping them).
    """
    total = len(reader) if limit is None else min(int(limit), len(reader))
    depths, motions, read = [], [], []
    bar = None
    if progress:
        bar = tqdm(total=total, desc="predict", unit="frame")
    try:
        for indices, _, batch_depths, batch_motions in iterate_sequence(predictor, reader, limit=limit,
                                                                        on_unreadable=on_unreadable):
            read.append(indices)
            if on_batch is not None:
                on_batch(indices, batch_depths)
            if keep_depths:
                depths.append(batch_depths)
            motions.append(batch_motions)
            if bar is not None:
                bar.update(len(batch_depths))
    finally:
        if bar is not None:
            bar.close()
    if not motions:
        raise HrjaxError(f"none of the {total} frames could be read")
    T = np.concatenate(motions)[1:].astype(np.float64)
    return SequencePrediction(np.concatenate(depths) if keep_depths else None, T, chain_relative_poses(T),
                              np.concatenate(read))


__all__ = [
    "Predictor",
    "SequencePrediction",
    "fresh_predictor",
    "iterate_sequence",
    "load_predictor",
    "predict_sequence",
    "read_run_config",
]
