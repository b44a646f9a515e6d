"""ImageNet ResNet18 weights: torchvision state dict -> hrjax .npz -> encoders.

The .npz holds one array per encoder variable, keyed by the variable's path in
:class:`~hrjax.models.resnet.ResNet18Encoder` joined with dots (``layer2.0.downsample_conv.kernel``),
already in flax layout. Loading is all or nothing: a missing, unexpected or mis-shaped key is an
error naming that key, and nothing is written to the encoder.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from flax import nnx

from hrjax.errors import HrjaxError

# torchvision's resnet18: (layer, first block's input channels, output channels, stride).
_LAYERS = ((1, 64, 64, 1), (2, 64, 128, 2), (3, 128, 256, 2), (4, 256, 512, 2))
# Keys of a torchvision state dict that the encoder has no use for, dropped by name.
_CLASSIFIER_KEYS = ("fc.weight", "fc.bias")
_BN_TORCH_TO_HRJAX = {"weight": "scale", "bias": "bias", "running_mean": "mean", "running_var": "var"}
_MAX_NAMED_KEYS = 5


def _resnet18_layout() -> tuple[list[tuple[str, str, tuple[int, ...]]], list[tuple[str, str, int]]]:
    """(convs, bns): (torch prefix, hrjax prefix, torch weight shape) and (torch, hrjax, channels)."""
    convs = [("conv1", "conv1", (64, 3, 7, 7))]
    bns = [("bn1", "bn1", 64)]
    for layer, in_ch, out_ch, stride in _LAYERS:
        for block in range(2):
            prefix = f"layer{layer}.{block}"
            block_in = in_ch if block == 0 else out_ch
            convs.append((f"{prefix}.conv1", f"{prefix}.conv1", (out_ch, block_in, 3, 3)))
            convs.append((f"{prefix}.conv2", f"{prefix}.conv2", (out_ch, out_ch, 3, 3)))
            bns.append((f"{prefix}.bn1", f"{prefix}.bn1", out_ch))
            bns.append((f"{prefix}.bn2", f"{prefix}.bn2", out_ch))
            if block == 0 and (stride != 1 or in_ch != out_ch):
                convs.append(
                    (f"{prefix}.downsample.0", f"{prefix}.downsample_conv", (out_ch, in_ch, 1, 1))
                )
                bns.append((f"{prefix}.downsample.1", f"{prefix}.downsample_bn", out_ch))
    return convs, bns


def _name_keys(keys: list[str]) -> str:
    shown = ", ".join(repr(k) for k in keys[:_MAX_NAMED_KEYS])
    more = len(keys) - _MAX_NAMED_KEYS
    return shown + (f" and {more} more" if more > 0 else "")


def convert_torchvision_resnet18(
    state_dict: Mapping[str, object], source: str = "state dict"
) -> dict[str, np.ndarray]:
    """torchvision resnet18 state dict (name -> array) -> hrjax encoder arrays (name -> float32).

    Conv weights (O, I, kh, kw) become flax kernels (kh, kw, I, O); BatchNorm weight, bias,
    running_mean, running_var become scale, bias, mean, var. ``fc.*`` and
    ``*.num_batches_tracked`` are dropped by name; any other unknown key, a missing key or a
    wrong shape raises HrjaxError naming it.
    """
    convs, bns = _resnet18_layout()
    expected: dict[str, tuple[str, tuple[int, ...], bool]] = {}
    optional = set(_CLASSIFIER_KEYS)
    for torch_prefix, hrjax_prefix, shape in convs:
        expected[f"{torch_prefix}.weight"] = (f"{hrjax_prefix}.kernel", shape, True)
    for torch_prefix, hrjax_prefix, channels in bns:
        for torch_name, hrjax_name in _BN_TORCH_TO_HRJAX.items():
            expected[f"{torch_prefix}.{torch_name}"] = (f"{hrjax_prefix}.{hrjax_name}", (channels,), False)
        optional.add(f"{torch_prefix}.num_batches_tracked")

    keys = set(state_dict)
    unexpected = sorted(k for k in keys - set(expected) - optional)
    if unexpected:
        raise HrjaxError(
            f"{source}: unexpected key(s) {_name_keys(unexpected)}; "
            "expected a torchvision resnet18 state dict"
        )
    missing = sorted(set(expected) - keys)
    if missing:
        raise HrjaxError(
            f"{source}: missing key(s) {_name_keys(missing)} of a torchvision resnet18 state dict"
        )

    converted = {}
    for torch_key, (hrjax_key, shape, is_conv) in expected.items():
        value = np.asarray(state_dict[torch_key])
        if value.shape != shape:
            raise HrjaxError(
                f"{source}: key {torch_key!r} has shape {value.shape}, "
                f"expected {shape} (torchvision resnet18)"
            )
        if not np.issubdtype(value.dtype, np.floating):
            raise HrjaxError(f"{source}: key {torch_key!r} has dtype {value.dtype}, expected floating point")
        value = value.astype(np.float32)
        converted[hrjax_key] = np.ascontiguousarray(value.transpose(2, 3, 1, 0)) if is_conv else value
    return converted


def read_resnet18_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The arrays of an .npz written by tools/convert_resnet18.py, as a dict."""
    path = Path(path)
    if not path.is_file():
        raise HrjaxError(f"{path}: pretrained ResNet18 weights not found")
    try:
        with np.load(path, allow_pickle=False) as archive:
            return {key: archive[key] for key in archive.files}
    except (OSError, ValueError, zipfile.BadZipFile) as error:
        raise HrjaxError(f"{path}: not a readable .npz file ({error})") from None


def load_resnet18_npz(
    encoder: nnx.Module,
    path: str | os.PathLike,
    *,
    weights: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Write ImageNet weights from ``path`` (or the already read ``weights``) into a ResNet18Encoder.

    For an encoder on n stacked images (3n input channels, e.g. 6 for the PoseNet pair), conv1's
    kernel is repeated n times over its input channels and divided by n (Monodepth2's
    multi-image encoder), so the pair (x, x) gives the same features as x alone. The keys must
    match the encoder's variables exactly and every shape must match (width 1 only).
    """
    if weights is None:
        weights = read_resnet18_npz(path)
    flat_state = list(nnx.to_flat_state(nnx.state(encoder)))
    names = {".".join(str(part) for part in var_path): (var_path, var) for var_path, var in flat_state}

    unexpected = sorted(set(weights) - set(names))
    if unexpected:
        raise HrjaxError(f"{path}: unexpected key(s) {_name_keys(unexpected)} for a ResNet18 encoder")
    missing = sorted(set(names) - set(weights))
    if missing:
        raise HrjaxError(f"{path}: missing key(s) {_name_keys(missing)} of a ResNet18 encoder")

    in_channels = encoder.in_channels
    new_values = []
    for name, (var_path, var) in names.items():
        value = np.asarray(weights[name], dtype=np.float32)
        if name == "conv1.kernel" and value.ndim == 4 and value.shape[2] != in_channels:
            if value.shape[2] == 0 or in_channels % value.shape[2]:
                raise HrjaxError(
                    f"{path}: key {name!r} has {value.shape[2]} input channels, which cannot be "
                    f"repeated to the encoder's {in_channels}"
                )
            repeats = in_channels // value.shape[2]
            value = np.concatenate([value] * repeats, axis=2) / repeats
        if value.shape != tuple(var.shape):
            raise HrjaxError(
                f"{path}: key {name!r} has shape {value.shape}, the encoder expects {tuple(var.shape)} "
                "(pretrained weights fit only width 1)"
            )
        new_values.append((var_path, value.astype(var.dtype)))
    nnx.update(encoder, nnx.from_flat_state(new_values))
