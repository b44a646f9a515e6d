"""Depth sharpening before the splat, as the official code's ``sharp`` (inverse_warp.py).

The official code, per example: ``dispr = 50 disp / max(disp)``; the pixels where skimage's
Sobel magnitude of ``dispr`` exceeds 3 are edges; every edge pixel takes the disparity of the
nearest non-edge pixel (``scipy.interpolate.griddata(..., method="nearest")``); the result is
inverted back to depth. Splatting the sharpened depth sends the blurred depth edges of a
DepthNet to the foreground or the background instead of smearing them between the two.

Here it is pure JAX (jit, vmap, shard_map, any backend). The nearest fill is exact (Euclidean,
like griddata's k-d tree) wherever the nearest kept pixel lies within ``radius`` columns, so
in particular wherever it lies within ``radius`` pixels: a column pass finds every pixel's
nearest kept pixel in each column (cumulative max / min of row indices, any distance), then
a row pass takes the best of the 2 radius + 1 nearest columns. Among equally near pixels it
picks one deterministically (griddata's choice depends on its tree); an edge pixel with no
kept pixel within ``radius`` columns keeps its disparity.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

# sharp(): dispr = 50 disp / max(disp), edges where skimage's sobel(dispr) > 3.
DISPARITY_SCALE = 50.0
EDGE_THRESHOLD = 3.0


def sobel_magnitude(image: ArrayLike) -> jax.Array:
    """(H, W) -> (H, W) skimage's ``filters.sobel``: ``sqrt(h^2 + v^2) / sqrt(2)`` of the 3x3
    Sobel kernels divided by 4, the border pixels 0 (scikit-image <= 0.18, the versions of the
    official code's Python 3.6; later versions reflect the border instead)."""
    f = jnp.asarray(image)
    h = (f[:-2, :-2] + 2 * f[:-2, 1:-1] + f[:-2, 2:] - f[2:, :-2] - 2 * f[2:, 1:-1] - f[2:, 2:]) / 4
    v = (f[:-2, :-2] + 2 * f[1:-1, :-2] + f[2:, :-2] - f[:-2, 2:] - 2 * f[1:-1, 2:] - f[2:, 2:]) / 4
    magnitude = jnp.sqrt(h * h + v * v) / math.sqrt(2.0)
    return jnp.pad(magnitude, 1)


def disparity_edges(disparity: ArrayLike, threshold: float = EDGE_THRESHOLD) -> jax.Array:
    """(H, W) positive disparity -> (H, W) bool: Sobel magnitude of 50 disp / max(disp) > 3."""
    disparity = jnp.asarray(disparity)
    scaled = disparity / jnp.max(disparity) * DISPARITY_SCALE
    return sobel_magnitude(scaled) > threshold


def _nearest_in_columns(keep: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(H, W) bool -> per pixel the row of the nearest kept pixel of its column (the upper one
    on a tie) and the row distance; a column without kept pixels gives distance ``H + W``."""
    H, W = keep.shape
    rows = jnp.broadcast_to(jnp.arange(H, dtype=jnp.int32)[:, None], (H, W))
    far = H + W
    above = jax.lax.cummax(jnp.where(keep, rows, -far), axis=0)
    below = jax.lax.cummin(jnp.where(keep, rows, H + far), axis=0, reverse=True)
    up_distance, down_distance = rows - above, below - rows
    take_up = up_distance <= down_distance
    source_row = jnp.clip(jnp.where(take_up, above, below), 0, H - 1)
    distance = jnp.minimum(jnp.minimum(up_distance, down_distance), far)
    return source_row, distance


def _shift_columns(x: jax.Array, offset: int, fill) -> jax.Array:
    """``result[:, j] = x[:, j + offset]``, ``fill`` where ``j + offset`` leaves the image."""
    W = x.shape[1]
    r = abs(offset)
    padded = jnp.pad(x, ((0, 0), (r, r)), constant_values=fill)
    return padded[:, r + offset : r + offset + W]


def nearest_fill(values: ArrayLike, keep: ArrayLike, radius: int = 16) -> jax.Array:
    """(H, W) ``values`` with every pixel outside ``keep`` replaced by the value of the nearest
    kept pixel (Euclidean distance; exact when it lies within ``radius`` columns, see the module
    docstring). Kept pixels are unchanged; with no kept pixel within ``radius`` columns a pixel
    keeps its own value. ``radius`` >= 0 (static)."""
    values = jnp.asarray(values)
    keep = jnp.asarray(keep, bool)
    H, W = keep.shape
    source_row, distance = _nearest_in_columns(keep)
    column_value = jnp.take_along_axis(values, source_row, axis=0)
    far = H + W
    best = jnp.full((H, W), far * far + radius * radius + 1, jnp.int32)
    best_value = values
    # Offsets from the nearest column outwards: a strict comparison keeps the nearer column
    # (then the left one) among equally near candidates.
    for offset in sorted(range(-radius, radius + 1), key=lambda d: (abs(d), d)):
        candidate = _shift_columns(distance, offset, far) ** 2 + offset * offset
        candidate_value = _shift_columns(column_value, offset, 0)
        better = candidate < best
        best = jnp.where(better, candidate, best)
        best_value = jnp.where(better, candidate_value, best_value)
    found = best < far * far
    return jnp.where(keep, values, jnp.where(found, best_value, values))


def sharpen_depth(depth: ArrayLike, radius: int = 16) -> jax.Array:
    """(H, W) depth -> (H, W) depth whose disparity edges (``disparity_edges``) are refilled
    from the nearest non-edge pixel, as ``1 / nearest_fill(1 / depth, ~edges)`` (the official
    code inverts every pixel twice too). No gradient (the splat does not take one)."""
    depth = jax.lax.stop_gradient(jnp.asarray(depth))
    disparity = 1.0 / depth
    keep = ~disparity_edges(disparity) & (disparity > 0)
    return 1.0 / nearest_fill(disparity, keep, radius)
