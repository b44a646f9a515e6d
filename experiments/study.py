"""Resumable studies: rows (configs) x seeds, each trained with held-out evaluation, one JSON.

The machinery of ``experiments.ablation`` (the paper's Table III at CPU scale),
``experiments.stability`` (the causes of the training collapse) and ``experiments.lr_schedule``. A
run is one (row, seed, world, steps): it trains in ``OUT/runs/<world>/<row>/seed<seed>``
(checkpoints there, so an interrupted run resumes), is evaluated on the held-out set every
``--eval-every`` steps, and is appended to ``OUT/results.json`` when it finishes; a rerun skips what
is there. ``OUT/results_<world>_<steps>.md`` (mean +- standard deviation over seeds, the steps'
differences, the held-out curves' medians), ``.png`` beside it (bars with error bars) and
``OUT/curves_<world>_<steps>.png`` (held-out abs_rel / RPE against the step) are rewritten from the
JSON after every run.

Worlds:
  synthetic  train on the rendered street (4 drives), score on a drive of another world seed
             (exact depth and poses);
  kitti06    self-supervised training on the 51 real frames of KITTI odometry sequence 06
             (``benchmarks.common.kitti_samples_dir``: $HRJAX_KITTI_SAMPLES or
             ../shared/data/kitti_samples; no label is used), then
             the trajectory of the same frames against the ground truth: transductive, pose only.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from benchmarks.common import kitti_samples_dir
from benchmarks.timing import machine

WORLDS = ("synthetic", "kitti06")
DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "a1")
POSE_KEYS = ("rpe_trans", "rpe_rot", "snippet_ate", "ate")
# The headline pose metric: the 5-frame ATE (scaled per snippet) averaged over the last two
# held-out evaluations, so that one evaluation's oscillation does not decide a row.
LAST_TWO = "snippet_ate_last2"
DERIVED_KEYS = (LAST_TWO,)
HEADLINE = {"synthetic": ("abs_rel", "a1", "rpe_trans", "rpe_rot", LAST_TWO),
            "kitti06": ("rpe_rot", "rpe_trans", "ate", LAST_TWO)}
HIGHER_IS_BETTER = ("a1", "steps")  # steps: the demo study's steps trained in its time budget
# Pose outcomes are bimodal (a run learns the motion or does not): a run whose RPE translation
# ends above this (metres per frame pair) is counted as a failure beside the means.
FAILED_RPE_TRANS = 0.5
# The other failure: a DepthNet left at the constant-depth error (0.435 on the synthetic test
# drive; trained runs end at 0.14-0.28) while the pose may still learn, which the RPE rule misses.
COLLAPSED_ABS_REL = 0.40


@dataclasses.dataclass(frozen=True)
class Row:
    """One config of a study: ``overrides`` (``--set`` strings) applied to the study's base."""

    name: str
    overrides: tuple[str, ...]
    description: str


# ------------------------------------------------------------------------------------ worlds

def stage_kitti06(out: Path) -> Path:
    """A KITTI odometry layout of the 51 sample frames of sequence 06 under ``OUT/data``.

    The frames are symbolic links to the samples (nothing is copied); calib.txt and poses/06.txt
    are written in the layout's own format from the samples' files.
    """
    samples = kitti_samples_dir() / "kitti_odometry"
    source = samples / "sequences" / "06"
    if not (source / "image_0").is_dir():
        raise SystemExit(f"world kitti06 needs the KITTI samples: {source / 'image_0'} not found "
                         "(set HRJAX_KITTI_SAMPLES)")
    root = out / "data" / "kitti06"
    frames = root / "sequences" / "06" / "image_0"
    if not frames.is_dir():
        frames.mkdir(parents=True)
        for image in sorted((source / "image_0").glob("*.png")):
            (frames / image.name).symlink_to(image.resolve())
        rows = (source / "calib_P0_P1.txt").read_text().split("\n")
        calib = [f"P{i}: {row.strip()}" for i, row in enumerate(r for r in rows if r.strip())]
        (root / "sequences" / "06" / "calib.txt").write_text("\n".join(calib) + "\n")
        (root / "poses").mkdir()
        (root / "poses" / "06.txt").write_text((source / "poses_frames_000000-000050.txt").read_text())
    return root


def world_overrides(world: str, out: Path) -> list[str]:
    if world == "synthetic":
        return [f"data.root={out / 'data' / 'synthetic'}"]
    if world == "kitti06":
        root = stage_kitti06(out)
        return ["data.dataset=kitti_odom", f"data.root={root}", "data.sequences=06",
                "data.eval_sequence=06", "data.eval_frames=51", "data.flip=true",
                "data.height=64", "data.width=192"]
    raise SystemExit(f"unknown world {world!r}; choose one of {', '.join(WORLDS)}")


def kitti06_baselines(out: Path) -> dict[str, dict]:
    """Zero motion and constant velocity along the optical axis on the kitti06 frames."""
    from hrjax.data import make_frame_reader
    from hrjax.eval.odometry import identity_trajectory, trajectory_metrics

    reader = make_frame_reader("kitti_odom", stage_kitti06(out), 64, 192, sequence="06")
    gt = np.asarray(reader.poses)
    forward = np.tile(np.eye(4), (len(gt), 1, 1))
    forward[:, 2, 3] = np.arange(len(gt), dtype=np.float64)  # one unit per frame; aligned away
    return {name: _pose_entry(trajectory_metrics(gt, traj)) for name, traj in
            (("zero_motion", identity_trajectory(len(gt))), ("constant_velocity", forward))}


# -------------------------------------------------------------------------------------- runs

def _pose_entry(pose: dict) -> dict:
    return {"rpe_trans": pose["rpe_trans"], "rpe_rot": pose["rpe_rot"],
            "snippet_ate": pose["snippet_ate"], "ate": pose["ate"]}


def _curve(workdir: Path) -> list[dict]:
    from hrjax.viz import read_metrics

    path = workdir / "metrics.jsonl"
    rows = read_metrics(path) if path.exists() else []
    return [{k: v for k, v in r.items() if k == "step" or k.startswith("eval/")}
            for r in rows if any(k.startswith("eval/") for k in r)]


def with_machine(machines: Sequence[str], here: str) -> list[str]:
    """The machines of a run's attempts, in order, with this attempt's: ``here`` appended unless
    the last attempt ran there too."""
    return [*machines] if machines and machines[-1] == here else [*machines, here]


def run_one(row: Row, seed: int, world: str, steps: int, out: Path, *, base_config: str,
            base_overrides: Sequence[str], eval_every: int) -> dict:
    """Trains and evaluates one (row, seed); returns its results.json entry."""
    from hrjax.config import load_config
    from hrjax.train.loop import train

    workdir = out / "runs" / world / row.name / f"seed{seed}"
    overrides = [*base_overrides, *world_overrides(world, out), *row.overrides,
                 f"train.seed={seed}", f"train.num_steps={steps}", f"train.eval_every={eval_every}",
                 f"train.checkpoint_every={max(eval_every, 100)}", "train.keep_checkpoints=1"]
    config = load_config(base_config, overrides)
    # The training time and the machines of earlier, interrupted attempts: a seed reproduces its
    # run bit for bit on one machine, not on another (the LR study's seed 2 on a Zen 3 and a Zen 4
    # parted by step 250), so the entry names where each attempt ran, jax versions included.
    clock = workdir / "seconds.json"
    earlier = json.loads(clock.read_text()) if clock.exists() else {}
    machines = with_machine(earlier.get("machines", []), machine())
    started = time.perf_counter()
    try:
        result = train(config, workdir, progress=sys.stderr.isatty())
    finally:
        seconds = earlier.get("seconds", 0.0) + time.perf_counter() - started
        clock.parent.mkdir(parents=True, exist_ok=True)
        clock.write_text(json.dumps({"seconds": seconds, "machines": machines}))
    curve = _curve(workdir)
    if not curve or curve[-1]["step"] != steps:
        raise RuntimeError(f"{workdir}: no held-out evaluation at step {steps}")
    final = curve[-1]
    depth = {k: final[f"eval/{k}"] for k in DEPTH_KEYS if f"eval/{k}" in final}
    pose = {k: final[f"eval/{k}"] for k in POSE_KEYS if f"eval/{k}" in final}
    return {
        "row": row.name, "seed": seed, "world": world, "steps": steps,
        "seconds": seconds,
        "depth": depth, "pose": pose, "curve": curve,
        "config": base_config, "overrides": list(row.overrides), "final_loss": result.final_loss,
        "machines": machines,
    }


# ------------------------------------------------------------------------------------ report

# Keys of results.json written before the studies took hrjax's metric names.
LEGACY_POSE_KEYS = {"ate_5frame": "snippet_ate"}


def load_results(out: Path) -> list[dict]:
    """OUT/results.json's entries, with legacy pose keys under their current names."""
    path = out / "results.json"
    results = json.loads(path.read_text()) if path.exists() else []
    for entry in results:
        pose = entry.get("pose", {})
        for old, new in LEGACY_POSE_KEYS.items():
            if old in pose:
                pose.setdefault(new, pose.pop(old))
    return results


def save_results(out: Path, results: list[dict]) -> None:
    path = out / "results.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    os.replace(tmp, path)


def finished_entry(results: list[dict], row: str, seed: int, world: str, steps: int) -> dict | None:
    """The recorded run of ``row`` and ``seed`` on ``world`` at ``steps``, or None: not run yet."""
    return next((e for e in _entries(results, row, world, steps) if e["seed"] == seed), None)


def _entries(results: list[dict], row: str, world: str, steps: int) -> list[dict]:
    """The runs of one row of one study (world and steps)."""
    return [e for e in results if e["row"] == row and e["world"] == world and e["steps"] == steps]


def _last_two_evaluations(entry: dict, key: str) -> float:
    """Mean of held-out ``key`` (its eval/ name) at the run's last two evaluation steps."""
    by_step = {c["step"]: c[key] for c in entry.get("curve", []) if c["step"] > 0 and key in c}
    last = sorted(by_step)[-2:]
    return float(np.mean([by_step[s] for s in last])) if len(last) == 2 else math.nan


def _value(entry: dict, key: str) -> float:
    if key == LAST_TWO:
        return _last_two_evaluations(entry, "eval/snippet_ate")
    return entry["depth"].get(key, entry["pose"].get(key, math.nan))


def failures(entries: list[dict]) -> int:
    """Runs of a row whose RPE translation ended above FAILED_RPE_TRANS."""
    return sum(1 for e in entries if e["pose"].get("rpe_trans", math.nan) > FAILED_RPE_TRANS)


def depth_collapses(entries: list[dict]) -> int:
    """Runs of a row whose held-out abs_rel ended above COLLAPSED_ABS_REL (flat depth maps)."""
    return sum(1 for e in entries if e["depth"].get("abs_rel", math.nan) > COLLAPSED_ABS_REL)


class Summary(NamedTuple):
    """One metric of one row over its seeds."""

    mean: float
    std: float  # nan for one seed
    n: int
    values: list[float]
    seeds: list[int]  # of ``values``, in the same order


def summarize(results: list[dict], rows: Sequence[str], world: str, steps: int) -> dict:
    """{row: {metric: Summary}} over the seeds of each row."""
    table = {}
    for name in rows:
        entries = _entries(results, name, world, steps)
        if not entries:
            continue
        table[name] = {}
        for key in (*DEPTH_KEYS, *POSE_KEYS, *DERIVED_KEYS):
            by_seed = {e["seed"]: _value(e, key) for e in entries}
            by_seed = {seed: v for seed, v in sorted(by_seed.items()) if not math.isnan(v)}
            values = list(by_seed.values())
            if values:
                std = float(np.std(values, ddof=1)) if len(values) > 1 else math.nan
                table[name][key] = Summary(float(np.mean(values)), std, len(values), values, list(by_seed))
    return table


def paired_differences(table: dict, a: str, b: str, key: str) -> list[float]:
    """Row b minus row a, seed by seed, over the seeds both have."""
    first, second = (dict(zip(table[r][key].seeds, table[r][key].values)) for r in (a, b))
    return [second[s] - first[s] for s in sorted(set(first) & set(second))]


class Paired(NamedTuple):
    """Row b against row a on one metric, paired by seed (a seed gives both rows the same data
    order and the same initial networks)."""

    mean: float  # of b - a
    se: float  # standard error of that mean
    t: float
    t_critical: float  # two-sided 95 % for n - 1 degrees of freedom
    better: int  # seeds where b is better than a
    n: int
    detectable: float  # the paired difference this n and spread find with 80 % power

    @property
    def significant(self) -> bool:
        return math.isfinite(self.t) and abs(self.t) > self.t_critical


def t_quantile(probability: float, dof: int) -> float:
    from scipy.stats import t

    return float(t.ppf(probability, dof))


def paired_comparison(table: dict, a: str, b: str, key: str) -> Paired | None:
    """b - a over the shared seeds, or None with fewer than two."""
    diffs = paired_differences(table, a, b, key)
    n = len(diffs)
    if n < 2:
        return None
    mean = float(np.mean(diffs))
    se = float(np.std(diffs, ddof=1) / math.sqrt(n))
    t = mean / se if se > 0 else math.copysign(math.inf, mean) if mean else 0.0
    critical = t_quantile(0.975, n - 1)
    sign = 1.0 if key in HIGHER_IS_BETTER else -1.0
    better = sum(1 for d in diffs if sign * d > 0)
    return Paired(mean, se, t, critical, better, n, (critical + t_quantile(0.8, n - 1)) * se)


def markdown(table: dict, world: str, steps: int, rows: dict[str, Row], baselines: dict | None = None,
             compare: Sequence[tuple[str, str]] = (), failed: dict[str, int] | None = None,
             collapsed: dict[str, int] | None = None) -> str:
    keys = HEADLINE[world]
    lines = [f"### world `{world}`, {steps} steps: mean +- std [median] over seeds", "",
             f"`{LAST_TWO}`: the 5-frame ATE averaged over the last two held-out evaluations. Failures: "
             f"runs whose RPE translation ends above {FAILED_RPE_TRANS} m"
             + (f"; depth collapses: runs whose abs_rel ends above {COLLAPSED_ABS_REL}." if collapsed else "."), "",
             "| row | seeds | failures | " + ("depth collapses | " if collapsed else "") + " | ".join(keys) + " |",
             "|---" * (len(keys) + 3 + bool(collapsed)) + "|"]
    for name, metrics in table.items():
        n = max(m[2] for m in metrics.values())
        cells = []
        for key in keys:
            if key in metrics:
                mean, std, values = metrics[key].mean, metrics[key].std, metrics[key].values
                spread = f" +- {std:.4f}" if not math.isnan(std) else ""
                cells.append(f"{mean:.4f}{spread} [{np.median(values):.4f}]")
            else:
                cells.append("-")
        count = (failed or {}).get(name)
        flat = f"{collapsed.get(name, '-')} | " if collapsed else ""
        lines.append(f"| `{name}` | {n} | {'-' if count is None else count} | {flat}" + " | ".join(cells) + " |")
    for name, pose in (baselines or {}).items():
        lines.append(f"| baseline: {name} | - | - | {'- | ' if collapsed else ''}" + " | ".join(
            f"{pose[k]:.4f}" if k in pose else "-" for k in keys) + " |")
    pairs = [(a, b) for a, b in compare if a in table and b in table]
    if pairs:
        lines += ["", "Paired by seed (second minus first): mean +- its standard error, t, and the seeds where",
                  "the second row is better; **bold** where |t| exceeds the two-sided 95 % value for n - 1",
                  "degrees of freedom (2.78 at n = 5, 4.30 at n = 3). Below each step, the smallest paired",
                  "difference that table finds with 80 % power (\"none larger than this\" when not bold):", "",
                  "| step | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
        for a, b in pairs:
            cells, detectable = [], []
            for key in keys:
                result = paired_comparison(table, a, b, key) if key in table[a] and key in table[b] else None
                if result is None:
                    cells.append("-")
                    detectable.append("-")
                    continue
                cell = (f"{result.mean:+.4f} +- {result.se:.4f} (t {result.t:+.2f}, "
                        f"{result.better}/{result.n} better)")
                cells.append(f"**{cell}**" if result.significant else cell)
                detectable.append(f"{result.detectable:.4f}")
            lines.append(f"| `{a}` -> `{b}` | " + " | ".join(cells) + " |")
            lines.append("| (detectable) | " + " | ".join(detectable) + " |")
    lines += ["", "Rows:", ""] + [f"- `{name}`: {rows[name].description} (`{' '.join(rows[name].overrides) or 'base'}`)"
                                  for name in table if name in rows]
    return "\n".join(lines) + "\n"


def curve_markdown(results: list[dict], rows: Sequence[str], world: str, steps: int, key: str) -> str:
    """Held-out ``key`` at every evaluation step of each row: median over seeds [min, max].

    Shows when the runs of a row learn, not only where they end: a mean at the last step mixes
    runs that have converged with runs that have not yet.
    """
    curves = {}
    for name in rows:
        entries = _entries(results, name, world, steps)
        by_step: dict[int, list[float]] = {}
        for e in entries:
            seen = set()
            for point in e["curve"]:  # a resumed run can log a step twice: count it once
                if point["step"] > 0 and point["step"] not in seen and f"eval/{key}" in point:
                    seen.add(point["step"])
                    by_step.setdefault(point["step"], []).append(point[f"eval/{key}"])
        if by_step:
            curves[name] = by_step
    if not curves:
        return ""
    step_list = sorted({s for by_step in curves.values() for s in by_step})
    lines = [f"Held-out `{key}` during training (median over seeds [min, max]):", "",
             "| row | " + " | ".join(f"step {s}" for s in step_list) + " |", "|---" * (len(step_list) + 1) + "|"]
    for name, by_step in curves.items():
        cells = [f"{np.median(v):.3f} [{min(v):.3f}, {max(v):.3f}]" if (v := by_step.get(s)) else "-"
                 for s in step_list]
        lines.append(f"| `{name}` | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(table: dict, world: str, steps: int, path: Path, baselines: dict | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = HEADLINE[world]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.2 * len(keys), 3.6), squeeze=False)
    names = list(table)
    for ax, key in zip(axes[0], keys):
        means = [table[n].get(key, (math.nan,) * 4)[0] for n in names]
        stds = [table[n].get(key, (0, 0))[1] for n in names]
        stds = [0.0 if (s is None or math.isnan(s)) else s for s in stds]
        ax.bar(range(len(names)), means, yerr=stds, capsize=3, color="tab:blue", alpha=0.8)
        for n_i, n in enumerate(names):
            values = table[n][key].values if key in table[n] else []
            ax.plot([n_i] * len(values), values, "k.", ms=3)
        lines = [pose[key] for pose in (baselines or {}).values() if key in pose]
        for b_i, (bname, pose) in enumerate((baselines or {}).items()):
            if key in pose:
                ax.axhline(pose[key], ls="--", lw=1, color=f"C{b_i + 1}", label=bname)
        finite = [m for m in means if m > 0 and math.isfinite(m)]
        if finite and lines and max(lines) > 10 * max(finite):
            ax.set_yscale("log")  # a far baseline (zero motion) would flatten the bars
        ax.set_xticks(range(len(names)))
        ax.set_xticklabels(names, rotation=60, ha="right", fontsize=7)
        ax.set_title(key, fontsize=9)
        if baselines:
            ax.legend(fontsize=6)
    fig.suptitle(f"{world}, {steps} steps: mean +- std over seeds (dots: seeds)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_curves(results: list[dict], rows: Sequence[str], world: str, steps: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in ("abs_rel", "rpe_trans", "rpe_rot") if world == "synthetic" or k != "abs_rel"]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.4), squeeze=False)
    for color, name in enumerate(rows):
        entries = _entries(results, name, world, steps)
        for ax, key in zip(axes[0], keys):
            for i, e in enumerate(entries):
                points = [(c["step"], c.get(f"eval/{key}", math.nan)) for c in e["curve"]]
                x, y = zip(*points) if points else ((), ())
                ax.plot(x, y, color=f"C{color % 10}", lw=0.9, alpha=0.8, label=name if i == 0 else None)
    for ax, key in zip(axes[0], keys):
        ax.set_xlabel("step")
        ax.set_title(f"held-out {key}", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def machines_markdown(entries: list[dict]) -> str:
    """Where the runs trained: each machine with its runs, and the runs that moved between
    machines (a resumed run; its numbers are not bit-reproducible on either). Empty for results
    written before runs recorded their machines."""
    by_machine: dict[str, list[str]] = {}
    moved = []
    for e in entries:
        machines = e.get("machines", [])
        for name in dict.fromkeys(machines):
            by_machine.setdefault(name, []).append(f"{e['row']} seed {e['seed']}")
        if len(set(machines)) > 1:
            moved.append(f"{e['row']} seed {e['seed']}")
    if not by_machine:
        return ""
    lines = ["", "Machines (a run is bit-reproducible on its machine only):", ""]
    lines += [f"- {name}: {len(runs)} run{'s' * (len(runs) > 1)} ({', '.join(runs)})"
              for name, runs in by_machine.items()]
    if moved:
        lines.append(f"- resumed on another machine: {', '.join(moved)}")
    return "\n".join(lines) + "\n"


def write_report(out: Path, results: list[dict], rows: dict[str, Row], world: str, steps: int,
                 compare: Sequence[tuple[str, str]] = (), title: str = "") -> None:
    names = [n for n in rows if _entries(results, n, world, steps)]
    if not names:
        return
    table = summarize(results, names, world, steps)
    baselines = kitti06_baselines(out) if world == "kitti06" else None
    failed = {n: failures(_entries(results, n, world, steps)) for n in names}
    collapsed = ({n: depth_collapses(_entries(results, n, world, steps)) for n in names}
                 if "abs_rel" in HEADLINE[world] else None)
    text = markdown(table, world, steps, rows, baselines, compare, failed, collapsed)
    text += machines_markdown([e for n in names for e in _entries(results, n, world, steps)])
    for key in ("abs_rel", "rpe_trans") if world == "synthetic" else ("rpe_trans", "rpe_rot"):
        curve = curve_markdown(results, names, world, steps, key)
        text += "\n" + curve if curve else ""
    report = out / f"results_{world}_{steps}.md"
    report.write_text((f"# {title}\n\n" if title else "") + text)
    plot(table, world, steps, out / f"results_{world}_{steps}.png", baselines)
    plot_curves(results, names, world, steps, out / f"curves_{world}_{steps}.png")


# --------------------------------------------------------------------------------------- CLI

def main(argv: Sequence[str] | None, rows: dict[str, Row], *, description: str, base_config: str,
         base_overrides: Sequence[str], default_steps: int, default_seeds: Sequence[int],
         default_out: str, compare: Sequence[tuple[str, str]] = ()) -> int:
    import argparse

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--rows", nargs="+", default=list(rows), choices=list(rows), metavar="ROW",
                        help=f"rows to run (default all: {', '.join(rows)})")
    parser.add_argument("--seeds", nargs="+", type=int, default=list(default_seeds), metavar="S")
    parser.add_argument("--steps", type=int, default=default_steps)
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--world", choices=WORLDS, default="synthetic")
    parser.add_argument("--out", default=default_out, metavar="DIR")
    parser.add_argument("--set", dest="overrides", nargs="+", default=[], metavar="KEY=VALUE",
                        help="extra overrides for every row (after the study's base)")
    parser.add_argument("--report-only", action="store_true", help="rewrite the tables and plots only")
    args = parser.parse_args(argv)

    out = Path(args.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    results = load_results(out)
    todo = [(r, s) for s in args.seeds for r in args.rows]
    if not args.report_only:
        for index, (name, seed) in enumerate(todo, 1):
            if finished_entry(results, name, seed, args.world, args.steps) is not None:
                print(f"[{index}/{len(todo)}] {name} seed {seed}: done, skipped", flush=True)
                continue
            print(f"[{index}/{len(todo)}] {name} seed {seed}: training {args.steps} steps ({args.world})",
                  flush=True)
            entry = run_one(rows[name], seed, args.world, args.steps, out, base_config=base_config,
                            base_overrides=[*base_overrides, *args.overrides], eval_every=args.eval_every)
            results = load_results(out) + [entry]
            save_results(out, results)
            headline = {k: round(_value(entry, k), 4) for k in HEADLINE[args.world]}
            print(f"[{index}/{len(todo)}] {name} seed {seed}: {entry['seconds'] / 60:.1f} min, {headline}",
                  flush=True)
            write_report(out, results, rows, args.world, args.steps, compare, description)
    write_report(out, results, rows, args.world, args.steps, compare, description)
    print(f"results: {out / 'results.json'}; tables: {out}/results_{args.world}_{args.steps}.md")
    return 0
