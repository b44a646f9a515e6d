"""Throughput of the training data pipeline on KITTI-sized frames, against the obvious loader.

Writes 1242x375 frames (PNG or JPEG, textured like a street: smooth structure plus fine noise,
so the codecs work as hard as on camera images) in the KITTI raw layout to a temporary folder,
then measures, for each output size:

- the obvious loader: one thread, ``cv2.imread`` + colour conversion + ``cv2.resize`` +
  ``np.stack``, per batch of pairs (two frames per pair);
- where one frame's time goes, single-threaded on the same files: read (the bytes), decode,
  convert (BGR -> RGB float32 in [0, 1]), resize, and the batch's assembly, the five stages
  timed interleaved (``benchmarks.timing.interleaved``), each over the frames of a batch;
- ``hrjax.data.pipeline.BatchIterator`` over ``KittiRawPairs`` (what ``hrjax train`` runs) with
  1, 2, ... threads, in pairs per second after a warm-up;
- the same source through grain (``MapDataset.shuffle().map(load).batch()`` read with
  ``ReadOptions(num_threads=...)``), when grain is installed: the JAX ecosystem's loader on the
  same frames and the same per-example work.

    python -m benchmarks.bench_data [--sizes 256x832 128x416] [--threads 1 2] [--formats png jpg]
                                    [--frames 48] [--batches 12] [--json FILE]

Decoding and resizing run in OpenCV, which releases the GIL, so the pipeline's rate scales with
the threads up to the cores (check the ``--threads`` rows against ``os.cpu_count()``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from benchmarks.timing import interleaved, machine, once
from hrjax.data.images import resize_image
from hrjax.data.kitti_raw import KittiRawPairs
from hrjax.data.pipeline import BatchIterator

KITTI_SIZE = (375, 1242)
DRIVE = "2011_09_26/2011_09_26_drive_0001_sync"
# KITTI raw 2011_09_26's rectified camera 02 (S_rect_02, P_rect_02), enough for the loader.
CALIB = ("S_rect_02: 1.242000e+03 3.750000e+02\n"
         "P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 "
         "1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\n")
BATCH = 4


def street_like(rng: np.random.Generator) -> np.ndarray:
    """(375, 1242, 3) uint8: large smooth structure plus pixel noise (an image codecs cannot cheat on)."""
    h, w = KITTI_SIZE
    coarse = rng.uniform(0, 255, (12, 40, 3)).astype(np.float32)
    image = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    image += rng.normal(0, 12, image.shape).astype(np.float32)
    return np.clip(image, 0, 255).astype(np.uint8)


def write_raw_layout(root: Path, frames: int, fmt: str) -> Path:
    """A KITTI raw folder with ``frames`` frames of camera 02; returns the split file (pairs t, t+1)."""
    (root / "2011_09_26").mkdir(parents=True, exist_ok=True)
    (root / "2011_09_26" / "calib_cam_to_cam.txt").write_text(CALIB)
    folder = root / DRIVE / "image_02" / "data"
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpg" else []
    for frame in range(frames):
        cv2.imwrite(str(folder / f"{frame:010d}.{fmt}"), street_like(rng), params)
    split = root / "split.txt"
    split.write_text("".join(f"{DRIVE} {frame} l\n" for frame in range(frames - 1)))
    return split


def obvious_batch(paths: list[tuple[Path, Path]], height: int, width: int) -> dict[str, np.ndarray]:
    """The loader everyone writes first: one thread, imread, convert, resize, stack."""
    def load(path):
        image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
        return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)

    pairs = [(load(ref), load(tgt)) for ref, tgt in paths]
    return {"reference": np.stack([p[0] for p in pairs]), "target": np.stack([p[1] for p in pairs])}


def breakdown(paths: list[Path], height: int, width: int, repeats: int = 3) -> dict[str, float]:
    """Ms per frame of read, decode, convert and resize, and ms per batch of assembly.

    Each stage runs over all of ``paths`` on the previous stage's outputs (computed once
    beforehand), the five stages interleaved over ``repeats`` rounds; the median round's time
    divided by the frames (batches) it handled."""
    data = [np.fromfile(path, np.uint8) for path in paths]
    decoded = [cv2.imdecode(d, cv2.IMREAD_UNCHANGED) for d in data]

    def convert(image):
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32) * np.float32(1 / 255)

    converted = [convert(image) for image in decoded]
    frames = [resize_image(image, height, width) for image in converted]
    starts = range(0, len(frames) - 2 * BATCH + 1, 2 * BATCH)

    def assemble():
        for start in starts:
            np.stack(frames[start:start + BATCH])
            np.stack(frames[start + BATCH:start + 2 * BATCH])

    stages = {
        "read": lambda: [np.fromfile(path, np.uint8) for path in paths],
        "decode": lambda: [cv2.imdecode(d, cv2.IMREAD_UNCHANGED) for d in data],
        "convert": lambda: [convert(image) for image in decoded],
        "resize": lambda: [resize_image(image, height, width) for image in converted],
        "assemble": assemble if starts else None,
    }
    per = {key: len(paths) for key in ("read", "decode", "convert", "resize")} | {"assemble": len(starts)}
    times = interleaved(stages, warmup=0, repeats=repeats)
    return {key: t.median_ms / per[key] for key, t in times.items() if t.runs}


def pairs_per_second(iterator, batches: int) -> float:
    """Pairs per second of ``batches`` batches of ``iterator``, after 2 warm-up batches."""
    for _ in range(2):
        next(iterator)

    def run():
        for _ in range(batches):
            next(iterator)

    return batches * BATCH / once(run)[1]


def pipeline_rate(source, threads: int, batches: int) -> float:
    """Pairs per second of BatchIterator with ``threads`` decoding threads."""
    with BatchIterator(source, BATCH, seed=0, num_threads=threads, prefetch=max(2, threads)) as it:
        return pairs_per_second(it, batches)


def grain_rate(source, threads: int, batches: int) -> float | None:
    """Pairs per second of grain's threaded MapDataset pipeline over ``source``; None without grain."""
    try:
        import grain
    except ImportError:
        return None
    rng = np.random.default_rng(0)
    flips = rng.uniform(size=len(source)) < 0.5
    dataset = (grain.MapDataset.range(len(source)).shuffle(seed=0).repeat()
               .map(lambda i: source.load(int(i), bool(flips[i])))
               .batch(BATCH, batch_fn=lambda ex: {k: np.stack([e[k] for e in ex]) for k in ex[0]}))
    options = grain.ReadOptions(num_threads=threads, prefetch_buffer_size=2 * threads * BATCH)
    return pairs_per_second(iter(dataset.to_iter_dataset(options)), batches)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["256x832", "128x416"], help="output HxW")
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--formats", nargs="+", default=["png", "jpg"], choices=("png", "jpg"))
    parser.add_argument("--frames", type=int, default=48, help="frames written per format")
    parser.add_argument("--batches", type=int, default=12, help="timed batches of 4 pairs per row")
    parser.add_argument("--json", metavar="FILE")
    args = parser.parse_args(argv)
    print(machine(), f"| opencv {cv2.__version__} "
          f"(its own threads: {cv2.getNumThreads()})")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in args.formats:
            root = Path(tmp) / fmt
            split = write_raw_layout(root, args.frames, fmt)
            size_kib = np.mean([p.stat().st_size for p in (root / DRIVE / "image_02" / "data").iterdir()]) / 1024
            for shape in args.sizes:
                height, width = (int(v) for v in shape.split("x"))
                source = KittiRawPairs(root, split, height, width)
                pairs = [(ref, tgt) for ref, tgt, _ in source.pairs]
                obvious_batch(pairs[:BATCH], height, width)  # warm the page cache and OpenCV
                firsts = range(0, min(len(pairs), args.batches * BATCH) - BATCH + 1, BATCH)
                _, seconds = once(lambda: [obvious_batch(pairs[first:first + BATCH], height, width)
                                           for first in firsts])
                obvious = len(firsts) * BATCH / seconds
                parts = breakdown([p for pair in pairs[:BATCH] for p in pair], height, width)
                row = {"format": fmt, "file_kib": size_kib, "size": shape, "obvious_pairs_per_s": obvious,
                       "per_frame_ms": parts}
                line = (f"{fmt} ({size_kib:.0f} KiB/frame) -> {shape}: obvious loader {obvious:.1f} pairs/s; "
                        "per frame " + ", ".join(f"{k} {v:.2f} ms" for k, v in parts.items()))
                for threads in args.threads:
                    rate = pipeline_rate(source, threads, args.batches)
                    row[f"pipeline_{threads}_threads_pairs_per_s"] = rate
                    line += f"; BatchIterator {threads} thread{'s' if threads > 1 else ''}: {rate:.1f} pairs/s"
                    rate = grain_rate(source, threads, args.batches)
                    if rate is not None:
                        row[f"grain_{threads}_threads_pairs_per_s"] = rate
                        line += f", grain {rate:.1f}"
                print(line, flush=True)
                rows.append(row)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
