"""The synthetic street as data: consecutive pairs in memory, and datasets on disk in the KITTI
odometry layout (sequences/XX/image_2, calib.txt, times.txt, poses/XX.txt, exact depth)."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from hrjax.data.synthetic.raycast import render
from hrjax.data.synthetic.scene import STEREO_BASELINE, kitti_like_intrinsics, make_scene, make_trajectory
from hrjax.errors import HrjaxError


def synthetic_pair(height: int, width: int, seed: int = 0, frame: int = 0) -> dict[str, np.ndarray]:
    """A consecutive pair with exact depths, K and ``T_ref_from_tgt`` (target = frame + 1).

    Returns dict(target (H,W,3), reference (H,W,3), target_depth (H,W), reference_depth (H,W),
    K (3,3), T_ref_from_tgt (4,4)); images and depths float32, K and the pose float64.
    """
    scene = make_scene(seed)
    poses = make_trajectory(frame + 2, seed)
    K = kitti_like_intrinsics(height, width)
    reference, reference_depth = render(scene, poses[frame], K, height, width)
    target, target_depth = render(scene, poses[frame + 1], K, height, width)
    return dict(
        target=target,
        reference=reference,
        target_depth=target_depth,
        reference_depth=reference_depth,
        K=K,
        T_ref_from_tgt=np.linalg.inv(poses[frame]) @ poses[frame + 1],
    )


def sequence_seed(seed: int, sequence: int) -> int:
    """The scene seed of sequence ``sequence`` of a dataset made with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(sequence)]).generate_state(1)[0] >> 1)


def _format_row(values) -> str:
    return " ".join(f"{x:.12e}" for x in values)


def write_dataset(
    out_dir,
    num_sequences: int,
    num_frames: int,
    height: int,
    width: int,
    seed: int = 0,
    *,
    num_threads: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> Path:
    """Render ``num_sequences`` drives of ``num_frames`` frames in KITTI odometry layout.

    Writes ``sequences/XX/image_2/NNNNNN.png`` (8-bit RGB), ``sequences/XX/depth/NNNNNN.npy``
    (float32 exact z-depth of the rendered view), ``sequences/XX/calib.txt`` (P0..P3 as KITTI,
    P0 = P2 = K [I | 0]), ``sequences/XX/times.txt`` (10 Hz), ``poses/XX.txt`` (camera-to-world,
    12 numbers per line, first pose identity) and ``synthetic.json`` (the parameters). Output is
    a pure function of the arguments. ``progress(n)`` is called after every n frames written.
    """
    import cv2

    for name, value in (("sequences", num_sequences), ("frames", num_frames), ("height", height), ("width", width)):
        if int(value) < 1:
            raise HrjaxError(f"make-synthetic: --{name} must be positive, got {value}")
    if num_frames < 2:
        raise HrjaxError(f"make-synthetic: --frames must be at least 2 (training uses pairs), got {num_frames}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise HrjaxError(f"make-synthetic: {out} exists and is not a folder")
    K = kitti_like_intrinsics(height, width)
    P_left = np.hstack([K, np.zeros((3, 1))])
    P_right = np.hstack([K, np.array([[-K[0, 0] * STEREO_BASELINE], [0.0], [0.0]])])
    threads = num_threads or min(4, os.cpu_count() or 1)

    def write_frame(scene, pose, folder, index):
        image, depth = render(scene, pose, K, height, width)
        bgr = np.round(image[..., ::-1] * 255.0).astype(np.uint8)
        path = folder / "image_2" / f"{index:06d}.png"
        if not cv2.imwrite(str(path), bgr):
            raise HrjaxError(f"make-synthetic: cannot write {path}")
        np.save(folder / "depth" / f"{index:06d}.npy", depth)

    (out / "poses").mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(threads) as pool:
        for sequence in range(num_sequences):
            name = f"{sequence:02d}"
            folder = out / "sequences" / name
            (folder / "image_2").mkdir(parents=True, exist_ok=True)
            (folder / "depth").mkdir(parents=True, exist_ok=True)
            scene_seed = sequence_seed(seed, sequence)
            scene = make_scene(scene_seed)
            poses = make_trajectory(num_frames, scene_seed)
            with open(folder / "calib.txt", "w") as f:
                for label, P in (("P0", P_left), ("P1", P_right), ("P2", P_left), ("P3", P_right)):
                    f.write(f"{label}: {_format_row(P.reshape(-1))}\n")
            with open(folder / "times.txt", "w") as f:
                f.writelines(f"{0.1 * i:.6e}\n" for i in range(num_frames))
            with open(out / "poses" / f"{name}.txt", "w") as f:
                f.writelines(_format_row(T[:3].reshape(-1)) + "\n" for T in poses)
            futures = [pool.submit(write_frame, scene, poses[i], folder, i) for i in range(num_frames)]
            for future in futures:
                future.result()
                if progress is not None:
                    progress(1)
    meta = dict(generator="hrjax.data.synthetic", seed=int(seed), sequences=int(num_sequences),
                frames=int(num_frames), height=int(height), width=int(width), K=K.tolist(),
                sequence_seeds=[sequence_seed(seed, s) for s in range(num_sequences)])
    (out / "synthetic.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out
