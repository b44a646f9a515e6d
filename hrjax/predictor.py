"""A model in eval mode with jitted, fixed-batch depth and pose predictors (``Predictor``).

``fresh_predictor(config)`` is the untrained model training starts from; training's held-out
evaluation swaps a train state's weights in (``set_weights``), and ``hrjax.inference`` loads a
work directory's checkpoint into one. Batches are padded to a fixed size, so each function
compiles once. Monocular depth and translation are up to scale.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from hrjax import xla_options
from hrjax.config import Config
from hrjax.errors import HrjaxError
from hrjax.model_factory import build_model
from hrjax.refinement import refine_poses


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
        _, state = nnx.split(other.model)
        if jax_structure(state) != jax_structure(self._state):
            raise HrjaxError("use_weights: the other predictor's model has another structure")
        self.model, self._state, self.step, self.workdir = other.model, state, other.step, other.workdir

    def set_weights(self, params, batch_stats, step: int | None = None) -> None:
        """Takes the parameters and BatchNorm statistics of a train state (``nnx.State`` trees of
        this config's model, on any device), keeping the compiled functions."""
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
    """(treedef, [(shape, dtype)]): what two models' states must share to swap weights."""
    return jax.tree.structure(tree), [(x.shape, x.dtype) for x in jax.tree.leaves(tree)]


def fresh_model(config: Config, seed: int):
    """The HRModel of ``config`` initialised from ``seed``, BatchNorm on one device (eval needs no axis)."""
    return build_model(config.model, seed=seed, axis_name=None)


def fresh_predictor(config: Config, *, batch_size: int = 4) -> Predictor:
    """The untrained model of ``config`` (initialised from ``config.train.seed``, as training starts)."""
    return Predictor(config, fresh_model(config, config.train.seed), 0, None, batch_size)


__all__ = ["Predictor", "fresh_model", "fresh_predictor", "jax_structure"]
