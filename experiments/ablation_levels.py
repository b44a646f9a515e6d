"""Does the second PoseNet refine the first one's pose? Each level of the chain of every finished
study run with M >= 2, scored on the study's held-out drive.

    python -m experiments.ablation_levels [--out docs/results/ablation] [--world synthetic] [--rows R ...] [--seeds S ...]

A study run keeps its last checkpoint (``OUT/runs/<world>/<row>/seed<s>``); this loads it, chains
the relative poses of level m = 1..M over the held-out drive and scores them as the study does
(RPE, 5-frame ATE, ATE after 7-DoF alignment). Level 1 of an M = 2 model is that model's first
PoseNet alone, so the difference between the levels is paired within one run: the seed-to-seed
spread of the study's rows does not enter it. Writes ``OUT/levels_<world>.json`` and
``OUT/levels_<world>.md`` (per row: each level's mean +- std over seeds, and the mean
seed-by-seed difference, last level minus first, with its standard error).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

KEYS = ("rpe_trans", "rpe_rot", "snippet_ate", "ate")


def score_levels(workdir: Path) -> dict | None:
    """{level: pose metrics} of the run in ``workdir``, or None for a single-PoseNet run."""
    from hrjax.eval.heldout import heldout_set
    from hrjax.eval.odometry import chain_relative_poses, trajectory_metrics
    from hrjax.inference import load_predictor

    predictor = load_predictor(workdir)
    levels = predictor.config.model.num_pose_nets
    if levels < 2:
        return None
    heldout = heldout_set(predictor.config, workdir)
    if heldout is None or heldout.poses is None:
        raise SystemExit(f"{workdir}: no held-out poses to score against")
    scores = {}
    for level in range(1, levels + 1):
        motion = predictor.predict_poses(heldout.images[1:], heldout.images[:-1], heldout.K[1:], level=level)
        trajectory = chain_relative_poses(motion.astype(np.float64))
        metrics = trajectory_metrics(heldout.poses, trajectory)
        scores[str(level)] = {k: float(metrics[k]) for k in KEYS}  # str keys, as JSON writes them
    return {"step": predictor.step, "levels": scores}


def markdown(entries: list[dict], world: str) -> str:
    lines = [f"### Pose of each PoseNet level, world `{world}` (mean +- std over seeds)", "",
             "| row | seeds | level | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 3) + "|"]
    diffs = ["", "Last level minus level 1, seed by seed (mean, standard error; **bold** beyond two):", "",
             "| row | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 1) + "|"]
    for row in dict.fromkeys(e["row"] for e in entries):
        runs = [e for e in entries if e["row"] == row]
        levels = sorted({int(k) for e in runs for k in e["levels"]})
        for level in levels:
            cells = []
            for key in KEYS:
                values = [e["levels"][str(level)][key] for e in runs]
                std = f" +- {np.std(values, ddof=1):.4f}" if len(values) > 1 else ""
                cells.append(f"{np.mean(values):.4f}{std}")
            lines.append(f"| `{row}` | {len(runs)} | {level} | " + " | ".join(cells) + " |")
        cells = []
        for key in KEYS:
            d = [e["levels"][str(levels[-1])][key] - e["levels"]["1"][key] for e in runs]
            se = np.std(d, ddof=1) / math.sqrt(len(d)) if len(d) > 1 else math.nan
            cell = f"{np.mean(d):+.4f} (SE {se:.4f})"
            cells.append(f"**{cell}**" if se > 0 and abs(np.mean(d)) > 2 * se else cell)
        diffs.append(f"| `{row}` | " + " | ".join(cells) + " |")
    return "\n".join(lines + diffs) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/results/ablation", help="the study's output folder")
    parser.add_argument("--world", default="synthetic")
    parser.add_argument("--rows", nargs="+", help="only these rows (default: every row with M >= 2)")
    parser.add_argument("--seeds", nargs="+", type=int, help="only these seeds")
    args = parser.parse_args(argv)
    out = Path(args.out)
    results = json.loads((out / "results.json").read_text())
    entries = []
    for result in results:
        if result["world"] != args.world or (args.rows and result["row"] not in args.rows) or (
                args.seeds is not None and result["seed"] not in args.seeds):
            continue
        workdir = out / "runs" / args.world / result["row"] / f"seed{result['seed']}"
        if not workdir.is_dir():
            print(f"{workdir}: not here (runs are not committed), skipped", flush=True)
            continue
        scored = score_levels(workdir)
        if scored is None:
            continue
        entries.append({"row": result["row"], "seed": result["seed"], **scored})
        last = str(len(scored["levels"]))
        print(f"{result['row']} seed {result['seed']} (step {scored['step']}): RPE level 1 "
              f"{scored['levels']['1']['rpe_trans']:.4f} m, level {last} {scored['levels'][last]['rpe_trans']:.4f} m",
              flush=True)
    if not entries:
        print("no finished run with M >= 2")
        return 1
    (out / f"levels_{args.world}.json").write_text(json.dumps(entries, indent=1) + "\n")
    text = markdown(entries, args.world)
    (out / f"levels_{args.world}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
