"""Export ground-truth depth of a KITTI raw test split to gt_depths.npz, as Monodepth2 does.

    python tools/export_gt_depth.py --data-root KITTI_RAW --split-file splits/eigen/test_files.txt \
        --out gt_depths.npz

Each split line is "DATE/DRIVE FRAME SIDE". --source velodyne projects
DATE/DRIVE/velodyne_points/data/FRAME.bin with DATE/calib_*.txt (Monodepth2's Eigen export:
camera 2, depth = velodyne x); --source png reads the depth benchmark's
DATE/DRIVE/proj_depth/groundtruth/image_02/FRAME.png (its eigen_benchmark export). Like
Monodepth2, camera 2 is used whatever the side. The maps are stored as float32 under key
"data": one (N, H, W) array when all sizes agree, otherwise an object array of (H, W) maps.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from hrjax.errors import HrjaxError


def parse_split_line(line: str, path: str, line_no: int) -> tuple[str, int]:
    parts = line.split()
    if len(parts) not in (2, 3):
        raise HrjaxError(f"{path}:{line_no}: expected 'folder frame_index [side]', got '{line.strip()}'")
    try:
        return parts[0], int(parts[1])
    except ValueError:
        raise HrjaxError(f"{path}:{line_no}: frame index '{parts[1]}' is not an integer") from None


def export_gt_depths(
    data_root: str, split_file: str, *, source: str = "velodyne", vel_depth: bool = True, cam: int = 2, progress: bool = True
) -> list[np.ndarray]:
    """One float32 (H, W) depth map per split line."""
    from hrjax.eval.depth_io import read_depth_png
    from hrjax.eval.velodyne import generate_depth_map

    try:
        with open(split_file, encoding="utf-8") as f:
            lines = [(k, line) for k, line in enumerate(f, start=1) if line.strip()]
    except FileNotFoundError:
        raise HrjaxError(f"{split_file}: split file not found") from None
    if progress:
        from tqdm import tqdm

        lines = tqdm(lines, desc="export gt depth", unit="image")
    depths = []
    for line_no, line in lines:
        folder, frame = parse_split_line(line, split_file, line_no)
        if source == "velodyne":
            calib_dir = os.path.join(data_root, folder.split("/")[0])
            velo_path = os.path.join(data_root, folder, "velodyne_points", "data", f"{frame:010d}.bin")
            depth = generate_depth_map(calib_dir, velo_path, cam, vel_depth)
        elif source == "png":
            png = os.path.join(data_root, folder, "proj_depth", "groundtruth", f"image_0{cam}", f"{frame:010d}.png")
            if not os.path.exists(png):
                raise HrjaxError(f"{split_file}:{line_no}: {png} not found")
            depth = read_depth_png(png)
        else:
            raise HrjaxError(f"unknown source '{source}'; choose velodyne or png")
        depths.append(depth.astype(np.float32))
    if not depths:
        raise HrjaxError(f"{split_file}: no lines")
    return depths


def stack_depths(depths: list[np.ndarray]) -> np.ndarray:
    """(N, H, W) when all maps share a size, else a 1-D object array of maps."""
    if len({d.shape for d in depths}) == 1:
        return np.stack(depths)
    stacked = np.empty(len(depths), dtype=object)
    stacked[:] = depths
    return stacked


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-root", required=True, help="KITTI raw root (holding the date folders)")
    parser.add_argument("--split-file", required=True, help="test_files.txt of the split")
    parser.add_argument("--out", required=True, help="output .npz (key 'data')")
    parser.add_argument("--source", choices=("velodyne", "png"), default="velodyne")
    parser.add_argument(
        "--depth-from",
        choices=("velodyne-x", "camera-z"),
        default="velodyne-x",
        help="velodyne source: depth = velodyne x (Monodepth2's Eigen export) or camera z",
    )
    parser.add_argument("--cam", type=int, default=2, help="camera of the projection (Monodepth2: 2)")
    args = parser.parse_args(argv)
    try:
        depths = export_gt_depths(
            args.data_root, args.split_file, source=args.source, vel_depth=args.depth_from == "velodyne-x", cam=args.cam
        )
        np.savez_compressed(args.out, data=stack_depths(depths))
    except HrjaxError as err:
        print(f"export_gt_depth: error: {err}", file=sys.stderr)
        return 2
    print(f"{len(depths)} depth maps written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
