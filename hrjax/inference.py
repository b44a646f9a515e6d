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
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from hrjax.config import Config
from hrjax.errors import HrjaxError


@dataclasses.dataclass
class Predictor:
    """An HRModel in eval mode with jitted, fixed-batch predictors.

    config: the run's config; step: the checkpoint's step (0 for a fresh model); workdir: where
    it came from (None for a fresh model); batch_size: the compiled batch.
    """

    config: Config
    model: object
    step: int
    workdir: Path | None
    batch_size: int = 4

    def __post_init__(self):
        import jax.numpy as jnp
        from flax import nnx

        from hrjax import xla_options
        from hrjax.refinement import refine_poses

        self.model.eval()
        graphdef, state = nnx.split(self.model)
        self._state = state
        order = self.config.loss.compose_order

        def depth_fn(state, images):
            model = nnx.merge(graphdef, state)
            return 1.0 / model.depth_net(images)[0]

        def poses_fn(state, target, reference, K):
            model = nnx.merge(graphdef, state)
            tgt_depth = 1.0 / model.depth_net(target)[0]
            levels = refine_poses(list(model.pose_nets), target, reference, tgt_depth, K, order=order)
            return jnp.stack(levels, axis=1)  # (B, M, 4, 4)

        self._depth = xla_options.jit(depth_fn)
        self._poses = xla_options.jit(poses_fn)

    def use_weights(self, other: "Predictor") -> None:
        """Takes ``other``'s weights (same config) and keeps this predictor's compiled functions."""
        from flax import nnx

        _, state = nnx.split(other.model)
        if jax_structure(state) != jax_structure(self._state):
            raise HrjaxError("use_weights: the other predictor's model has another structure")
        self.model, self._state, self.step, self.workdir = other.model, state, other.step, other.workdir

    def set_weights(self, params, batch_stats, step: int | None = None) -> None:
        """Takes the parameters and BatchNorm statistics of a train state (``nnx.State`` trees of
        this config's model, on any device), keeping the compiled functions."""
        import jax
        from flax import nnx

        graphdef, _, _ = nnx.split(self.model, nnx.Param, nnx.BatchStat)
        model = nnx.merge(graphdef, jax.device_get(params), jax.device_get(batch_stats))
        model.eval()
        _, state = nnx.split(model)
        if jax_structure(state) != jax_structure(self._state):
            raise HrjaxError("set_weights: the train state has another structure than this predictor's model")
        self.model, self._state = model, state
        if step is not None:
            self.step = int(step)

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) the networks run at."""
        return self.config.data.height, self.config.data.width

    def _check(self, images: np.ndarray, name: str) -> np.ndarray:
        images = np.asarray(images, np.float32)
        if images.ndim != 4 or images.shape[1:] != (*self.image_size, 3):
            raise HrjaxError(
                f"{name}: expected (B, {self.image_size[0]}, {self.image_size[1]}, 3) images, got {images.shape}"
            )
        return images

    def _batched(self, fn: Callable, *arrays: np.ndarray) -> np.ndarray:
        """Runs ``fn(state, *chunk)`` on fixed-size chunks (the last one padded by repetition)."""
        total = len(arrays[0])
        outputs = []
        for start in range(0, total, self.batch_size):
            chunk = [a[start : start + self.batch_size] for a in arrays]
            n = len(chunk[0])
            if n < self.batch_size:
                chunk = [np.concatenate([c, np.repeat(c[-1:], self.batch_size - n, axis=0)]) for c in chunk]
            outputs.append(np.asarray(fn(self._state, *chunk))[:n])
        return np.concatenate(outputs) if outputs else np.zeros((0,))

    def predict_depth(self, images) -> np.ndarray:
        """(B, H, W, 3) images -> (B, H, W) float32 depth of the finest scale (1 / disparity)."""
        return self._batched(self._depth, self._check(images, "predict_depth"))

    def predict_poses(self, target, reference, K, *, level: int | None = None) -> np.ndarray:
        """(B, 4, 4) T_ref_from_tgt from the whole PoseNet chain (virtual views use the target's
        predicted depth). target, reference (B, H, W, 3); K (B, 3, 3) at the network size.

        level: the pose after PoseNet ``level`` (1..M) of the chain instead of the last.
        """
        levels = self.config.model.num_pose_nets
        if level is not None and not 1 <= level <= levels:
            raise HrjaxError(f"predict_poses: level {level} is not one of 1..{levels}")
        target = self._check(target, "predict_poses target")
        reference = self._check(reference, "predict_poses reference")
        K = np.asarray(K, np.float32)
        if K.shape != (len(target), 3, 3) or len(reference) != len(target):
            raise HrjaxError(
                f"predict_poses: {len(target)} targets, {len(reference)} references, K {K.shape}"
            )
        return self._batched(self._poses, target, reference, K)[:, (level or levels) - 1]


def jax_structure(tree):
    import jax

    return jax.tree.structure(tree), [(x.shape, x.dtype) for x in jax.tree.leaves(tree)]


def _fresh_model(config: Config, seed: int):
    from hrjax.train.state import build_model

    return build_model(config.model, seed=seed, axis_name=None)


def fresh_predictor(config: Config, *, batch_size: int = 4) -> Predictor:
    """The untrained model of ``config`` (initialised from ``config.train.seed``, as training starts)."""
    return Predictor(config, _fresh_model(config, config.train.seed), 0, None, batch_size)


def read_run_config(workdir: str | Path) -> Config:
    """The Config of a work directory (DIR/config.json); HrjaxError naming what is missing."""
    from hrjax.config import from_dict
    from hrjax.train.checkpoint import CONFIG_FILE, read_workdir_config

    workdir = Path(workdir)
    if not workdir.exists():
        raise HrjaxError(f"checkpoint directory not found: {workdir}")
    if not workdir.is_dir():
        raise HrjaxError(f"--checkpoint must be a work directory (with config.json and checkpoints/), got the file {workdir}")
    data = read_workdir_config(workdir)
    if data is None:
        raise HrjaxError(f"{workdir}: no {CONFIG_FILE}; is this a work directory of hrjax train or hrjax demo?")
    try:
        return from_dict(data)
    except HrjaxError as err:
        raise HrjaxError(f"{workdir / CONFIG_FILE}: {err}") from None
    except (TypeError, AttributeError) as err:
        raise HrjaxError(f"{workdir / CONFIG_FILE}: not an hrjax config ({err})") from None


def load_predictor(workdir: str | Path, *, step: int | None = None, batch_size: int = 4,
                   config: Config | None = None) -> Predictor:
    """The model of a work directory's newest checkpoint (or ``step``), in eval mode.

    The config comes from DIR/config.json unless given; a checkpoint whose arrays do not match
    that config's model is an HrjaxError naming the work directory and what differs.
    """
    import jax
    from flax import nnx

    from hrjax.train.checkpoint import CHECKPOINT_DIR, Checkpointer
    from hrjax.train.state import abstract_train_state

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
        state, meta = checkpointer.restore(template, config, step=step)
    finally:
        checkpointer.close()
    # Eval-mode BatchNorm uses the running statistics: no collective axis is needed here.
    graphdef, _, _ = nnx.split(nnx.eval_shape(lambda: _fresh_model(config, 0)), nnx.Param, nnx.BatchStat)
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
    from hrjax.eval.odometry import chain_relative_poses

    total = len(reader) if limit is None else min(int(limit), len(reader))
    depths, motions, read = [], [], []
    bar = None
    if progress:
        from tqdm import tqdm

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
