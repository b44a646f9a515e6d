"""hrjax predict: depth for every frame of a folder or video, and the chained trajectory.

    hrjax predict --checkpoint DIR --images DIR_OR_VIDEO [--intrinsics FILE] --out OUT

DIR is a work directory of ``hrjax train`` or ``hrjax demo`` (its newest checkpoint and
config.json). Writes OUT/depth/<frame>.png (16-bit, depth x 1000 in the model's units, clipped
to 65535; monocular depth is up to scale) and/or OUT/depth/<frame>.npy (float32), colour-mapped
previews OUT/preview/<frame>.png, and OUT/trajectory.txt: one KITTI row (camera-to-world 3x4)
per frame, chained from the predicted motions of consecutive frames, frame 0 at the origin.

A frame that cannot be read is skipped with a warning (``--strict``: a one-line error instead):
trajectory.txt then has the indexed form (13 columns, the frame index first, as kitti-odom-eval
reads it) without a row for that frame, the motion across the gap is predicted from the frames
on either side, and OUT/trajectory_missing.txt lists the missing frames and the pairs bridged.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from hrjax.errors import HrjaxError


DEPTH_PNG_SCALE = 1000.0  # 16-bit PNG value = depth * 1000 ("millimetres" of the model's units)
MISSING_FILE = "trajectory_missing.txt"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, metavar="DIR",
                        help="work directory of hrjax train / hrjax demo (its newest checkpoint)")
    parser.add_argument("--images", required=True, metavar="DIR_OR_VIDEO",
                        help="a folder of frames (sorted by name) or a video file OpenCV can read")
    parser.add_argument("--intrinsics", metavar="FILE",
                        help="KITTI calib.txt (P2, else P0), calib_cam_to_cam.txt, a 3x3 matrix or 4 normalised "
                        "numbers fx/W fy/H cx/W cy/H, for the frames at their size on disk (default: a calib.txt "
                        "next to or above the image folder)")
    parser.add_argument("--out", required=True, metavar="OUT", help="output folder")
    parser.add_argument("--format", choices=("png", "npy", "both"), default="png",
                        help="depth files: 16-bit PNG (depth x 1000), float32 .npy, or both (default png)")
    parser.add_argument("--full-size", action="store_true",
                        help="resize depth to the frames' size on disk (default: the network's size)")
    parser.add_argument("--limit", type=int, metavar="N", help="only the first N frames")
    parser.add_argument("--batch-size", type=int, default=4, metavar="B", help="frames per network call (default 4)")
    parser.add_argument("--json", metavar="OUT.json", help="write a summary (frames, files, checkpoint) as JSON")
    parser.add_argument("--strict", action="store_true",
                        help="stop at a frame that cannot be read (default: skip it with a warning)")
    parser.add_argument("--no-progress", action="store_true", help="do not show the progress bar")


def find_intrinsics(images: Path) -> Path | None:
    """A calib.txt beside the frames or one or two folders up (KITTI: sequences/XX/calib.txt)."""
    folder = images if images.is_dir() else images.parent
    for candidate in (folder / "calib.txt", folder.parent / "calib.txt", folder.parent.parent / "calib.txt"):
        if candidate.is_file():
            return candidate
    return None


class VideoFrames:
    """The frames of a video, decoded once at the network's size, with the FrameReader interface."""

    def __init__(self, path: Path, intrinsics_file, height: int, width: int, limit: int | None = None):
        import cv2

        from hrjax.data.images import resize_image
        from hrjax.data.intrinsics import read_intrinsics, resized_intrinsics

        capture = cv2.VideoCapture(str(path))
        if not capture.isOpened():
            raise HrjaxError(f"{path}: neither an image folder nor a video OpenCV can read")
        frames = []
        try:
            while limit is None or len(frames) < limit:
                ok, bgr = capture.read()
                if not ok:
                    break
                if bgr.ndim == 2:
                    bgr = np.repeat(bgr[..., None], 3, axis=-1)
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
                if not frames:
                    self.size = rgb.shape[:2]
                frames.append(resize_image(rgb, height, width))
        finally:
            capture.release()
        if not frames:
            raise HrjaxError(f"{path}: the video has no frames OpenCV can decode")
        K = resized_intrinsics(read_intrinsics(intrinsics_file, self.size), self.size, height, width)
        self.images = np.stack(frames)
        self.K = np.repeat(K[None], len(frames), axis=0).astype(np.float32)
        self.names = [f"{i:06d}" for i in range(len(frames))]

    def __len__(self) -> int:
        return len(self.images)

    def batches(self, batch_size: int, num_threads: int = 2, prefetch: int = 2, on_unreadable=None):
        for start in range(0, len(self), batch_size):
            indices = np.arange(start, min(start + batch_size, len(self)))
            yield self.images[indices], self.K[indices], indices


def open_frames(images: str, intrinsics: str | None, height: int, width: int, limit: int | None):
    """(reader, frame size on disk (H0, W0), intrinsics file) for a folder or a video."""
    from hrjax.data import make_frame_reader

    path = Path(images)
    if not path.exists():
        raise HrjaxError(f"--images {path}: no such folder or video file")
    calib = Path(intrinsics) if intrinsics else find_intrinsics(path)
    if calib is None:
        raise HrjaxError(f"--images {path}: no calib.txt beside or above the frames; give --intrinsics FILE")
    if not calib.is_file():
        raise HrjaxError(f"--intrinsics {calib}: file not found")
    if path.is_dir():
        reader = make_frame_reader("folder", path, height, width, intrinsics_file=str(calib))
        return reader, tuple(reader.groups[0].size), calib
    reader = VideoFrames(path, calib, height, width, limit)
    return reader, tuple(reader.size), calib


def write_depth_png16(path: Path, depth: np.ndarray) -> None:
    import cv2

    values = np.clip(np.round(np.asarray(depth, np.float64) * DEPTH_PNG_SCALE), 0, 65535).astype(np.uint16)
    if not cv2.imwrite(str(path), values):
        raise HrjaxError(f"{path}: cannot write depth PNG")


def _resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    height, width = size
    disparity = cv2.resize((1.0 / depth).astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
    return 1.0 / disparity


def write_missing(path: Path, missing: list[tuple[int, str]], names: list[str], read: np.ndarray) -> None:
    """OUT/trajectory_missing.txt: the frames left out and, per gap, the pair that bridges it."""
    read = [int(i) for i in read]
    lines = ["# frames that could not be read: trajectory.txt has no row for them (its first column is the",
             "# frame index); the pairs (i-1, i) and (i, i+1) of a missing frame i are replaced by the pair",
             "# of the frames read on either side of the gap", "# index name reason"]
    lines += [f"{index} {names[index]} {reason}" for index, reason in missing]
    for before, after in zip(read, read[1:]):
        if after - before > 1:
            lines.append(f"# gap: pairs ({names[before]}, {names[before + 1]}) .. ({names[after - 1]}, {names[after]}) "
                         f"missing, bridged by ({names[before]}, {names[after]})")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def run(args: argparse.Namespace) -> int:
    from hrjax.eval.trajectory_io import save_trajectory
    from hrjax.inference import load_predictor, predict_sequence
    from hrjax.viz import save_depth_png

    if args.limit is not None and args.limit < 1:
        raise HrjaxError(f"--limit {args.limit}: must be at least 1")
    if args.batch_size < 1:
        raise HrjaxError(f"--batch-size {args.batch_size}: must be at least 1")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise HrjaxError(f"--out {out}: exists and is not a folder")
    # Read the inputs before the (slow) model, so a wrong path fails at once.
    from hrjax.inference import read_run_config

    config = read_run_config(args.checkpoint)
    reader, size, calib = open_frames(args.images, args.intrinsics, config.data.height, config.data.width, args.limit)
    predictor = load_predictor(args.checkpoint, batch_size=args.batch_size, config=config)
    total = len(reader) if args.limit is None else min(args.limit, len(reader))
    names = reader.names
    depth_dir, preview_dir = out / "depth", out / "preview"
    try:
        depth_dir.mkdir(parents=True, exist_ok=True)
        preview_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise HrjaxError(f"--out {out}: cannot create ({err})") from None

    def write_batch(indices, depths):
        for index, depth in zip(indices, depths):
            if args.full_size:
                depth = _resize_depth(depth, size)
            name = names[index]
            if args.format in ("png", "both"):
                write_depth_png16(depth_dir / f"{name}.png", depth)
            if args.format in ("npy", "both"):
                np.save(depth_dir / f"{name}.npy", depth.astype(np.float32))
            save_depth_png(preview_dir / f"{name}.png", depth)

    missing: list[tuple[int, str]] = []

    def skip_frame(index, err):
        missing.append((int(index), " ".join(str(err).split())))
        print(f"hrjax predict: warning: skipping frame {names[index]}: {missing[-1][1]}", file=sys.stderr, flush=True)

    prediction = predict_sequence(predictor, reader, keep_depths=False, limit=total, progress=not args.no_progress,
                                  on_batch=write_batch, on_unreadable=None if args.strict else skip_frame)
    poses = prediction.poses
    (out / MISSING_FILE).unlink(missing_ok=True)  # of an earlier run into the same folder
    if missing:
        save_trajectory(out / "trajectory.txt", poses, frame_indices=prediction.frame_indices)
        write_missing(out / MISSING_FILE, missing, names, prediction.frame_indices)
    else:
        save_trajectory(out / "trajectory.txt", poses)
    print(f"{len(poses)} frames from {args.images} (checkpoint step {predictor.step} of {predictor.workdir}, "
          f"intrinsics {calib}) -> {out}"
          + (f"; {len(missing)} unreadable frame(s) skipped, listed in {out / MISSING_FILE}" if missing else ""))
    print(f"  depth: {depth_dir} ({args.format}, {'full size' if args.full_size else f'{config.data.width}x{config.data.height}'}),"
          f" previews: {preview_dir}, trajectory: {out / 'trajectory.txt'} ({len(poses)} rows, up to scale)")
    if args.json:
        summary = {
            "checkpoint": str(predictor.workdir), "step": predictor.step, "images": str(args.images),
            "intrinsics": str(calib), "num_frames": int(total), "depth_dir": str(depth_dir),
            "preview_dir": str(preview_dir), "trajectory": str(out / "trajectory.txt"), "format": args.format,
            "depth_png_scale": DEPTH_PNG_SCALE, "network_size": [config.data.height, config.data.width],
            "full_size": bool(args.full_size),
            "missing_frames": [{"index": i, "name": names[i], "reason": r} for i, r in missing],
        }
        try:
            Path(args.json).write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
        except OSError as err:
            raise HrjaxError(f"--json {args.json}: cannot write ({err})") from None
    return 0
