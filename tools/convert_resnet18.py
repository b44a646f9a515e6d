"""Convert a local torchvision ResNet18 state dict (.pth) into the .npz that hrjax encoders load.

    python tools/convert_resnet18.py resnet18-f37072fd.pth resnet18.npz

Reading .pth needs PyTorch (CPU is enough); torchvision is not needed. The output holds the
3-channel ImageNet weights in flax layout; the 6-channel PoseNet encoders get conv1 repeated
and halved when they load it (``hrjax.models.load_resnet18_npz``). ``fc.*`` and
``num_batches_tracked`` are dropped; any other unknown or missing key is an error.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from hrjax.errors import HrjaxError
from hrjax.models.pretrained import convert_torchvision_resnet18


def read_torch_state_dict(path: Path) -> dict[str, np.ndarray]:
    """A .pth state dict as name -> NumPy array (tensors only, loaded with weights_only=True)."""
    try:
        import torch
    except ImportError:
        raise HrjaxError(
            f"{path}: reading a .pth file needs PyTorch (pip install torch; the CPU build is enough)"
        ) from None
    if not path.is_file():
        raise HrjaxError(f"{path}: file not found")
    try:
        state_dict = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for unreadable or unsafe files
        reason = f"{type(error).__name__}: {error}".splitlines()[0]
        raise HrjaxError(f"{path}: cannot read as a PyTorch state dict ({reason})") from None
    if not isinstance(state_dict, Mapping):
        raise HrjaxError(f"{path}: expected a state dict (name -> tensor), got {type(state_dict).__name__}")
    arrays = {}
    for key, value in state_dict.items():
        if not isinstance(value, torch.Tensor):
            raise HrjaxError(
                f"{path}: key {key!r} holds a {type(value).__name__}, not a tensor; pass the model's "
                "state_dict() itself"
            )
        arrays[str(key)] = value.detach().cpu().numpy()
    return arrays


def convert(pth_path: str | Path, npz_path: str | Path) -> dict[str, np.ndarray]:
    """Read ``pth_path``, convert it and write ``npz_path``; returns the arrays written."""
    pth_path, npz_path = Path(pth_path), Path(npz_path)
    arrays = convert_torchvision_resnet18(read_torch_state_dict(pth_path), source=str(pth_path))
    if npz_path.suffix != ".npz":
        raise HrjaxError(f"{npz_path}: the output file must end in .npz")
    npz_path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(npz_path, **arrays)
    return arrays


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pth", type=Path, help="torchvision resnet18 state dict (.pth)")
    parser.add_argument("npz", type=Path, help="output file (.npz) for hrjax encoders")
    args = parser.parse_args(argv)
    try:
        arrays = convert(args.pth, args.npz)
    except HrjaxError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    num_values = sum(a.size for a in arrays.values())
    print(f"wrote {args.npz}: {len(arrays)} arrays, {num_values:,} values")
    return 0


if __name__ == "__main__":
    sys.exit(main())
