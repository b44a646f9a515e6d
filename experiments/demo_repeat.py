"""``hrjax demo`` as a user runs it, several times: with the paper's augmentation and without it
(the demo's default since the augmentation study, docs/results.md section 4), one run per seed,
and the spread over seeds.

    python -m experiments.demo_repeat [--seeds 0 1 2] [--minutes 10] [--variants V ...] [--out DIR]

Each run is the real command (``hrjax demo --workdir OUT/runs/<variant>/seed<S> --minutes M
--set train.seed=S`` and the variant's overrides); a run whose report.json exists is skipped,
so an interrupted study resumes. ``OUT/summary.json`` holds every run's report (depth and pose
of the untrained, trained and baseline models, the held-out evaluations during training, the
steps trained), ``OUT/summary.md`` the table and each variant against the demo's default paired
by seed, ``OUT/curves.png`` every run's held-out abs_rel against its step. ``--report-only``
rewrites those from the finished runs without training.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

# Every variant names augment.enabled, so that each means the same whatever the demo's default.
VARIANTS = {
    "augmentation_on": ["augment.enabled=true"],
    "augmentation_off": ["augment.enabled=false"],
    # further variants, run with --variants (not part of the default comparison)
    "augmentation_half": ["augment.enabled=true", "augment.probability=0.5"],  # the official --aug-prob 0.5
    "augmentation_bn_no_update": ["augment.enabled=true", "augment.posenet_batchnorm=batch_no_update"],
    # candidates for the demo's configuration by accuracy per wall-clock minute (issue 30), each
    # without augmentation (the study's control) and changing one thing of cpu_tiny
    "off_cosine": ["augment.enabled=false", "optim.schedule=cosine"],
    # the constant rate for three quarters of the budget, then the cosine: the 1000-step LR runs
    # annealed too early (docs/results.md section 5)
    "off_late_cosine": ["augment.enabled=false", "optim.schedule=cosine", "optim.decay_start=0.75"],
    "off_width_0.125": ["augment.enabled=false", "model.width=0.125"],
    "off_32x96": ["augment.enabled=false", "data.height=32", "data.width=96"],
    "off_96x288": ["augment.enabled=false", "data.height=96", "data.width=288"],
}
DEFAULT_VARIANTS = ("augmentation_on", "augmentation_off")
BASELINE_VARIANT = "augmentation_off"  # what hrjax demo trains by default (cpu_demo)
KEYS = ("abs_rel", "a1", "rpe_trans", "rpe_rot", "snippet_ate")


def run_demo(out: Path, variant: str, seed: int, minutes: float) -> dict:
    workdir = out / "runs" / variant / f"seed{seed}"
    report = workdir / "report.json"
    if not report.exists():
        cmd = [sys.executable, "-m", "hrjax", "demo", "--workdir", str(workdir), "--minutes", str(minutes),
               "--no-progress", "--set", f"train.seed={seed}", *VARIANTS[variant]]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
    return json.loads(report.read_text())


def _mean_std(values):
    values = [v for v in values if v is not None and math.isfinite(v)]
    if not values:
        return math.nan, math.nan
    return float(np.mean(values)), float(np.std(values, ddof=1)) if len(values) > 1 else math.nan


def summarize(runs: dict) -> str:
    lines = ["| demo | seeds | steps | " + " | ".join(KEYS) + " | lowest held-out abs_rel (step) |",
             "|---" * (len(KEYS) + 4) + "|"]
    baseline = None
    for variant, reports in runs.items():
        if not reports:
            continue
        cells = []
        for key in KEYS:
            mean, std = _mean_std([_value(r, key) for r in reports])
            cells.append(f"{mean:.4f} +- {std:.4f}" if not math.isnan(std) else f"{mean:.4f}")
        steps = "/".join(str(r["run"]["steps"]) for r in reports)
        # "lowest" (the report's key since 2026-12-21; "best" before): on the test drive, a diagnostic
        lowest = [r.get("lowest", r.get("best")) for r in reports]
        low = ", ".join(f"{r['eval/abs_rel']:.3f} ({r['step']})" for r in lowest if r)
        lines.append(f"| {variant} | {len(reports)} | {steps} | " + " | ".join(cells) + f" | {low} |")
        baseline = reports[0]
    if baseline is not None:
        cells = [f"{baseline['depth']['baseline'][k]:.4f}" if k in ("abs_rel", "a1")
                 else f"{baseline['pose']['baseline'][k]:.4f}" for k in KEYS]
        lines.append("| constant depth / zero motion | - | - | " + " | ".join(cells) + " | - |")
    return "\n".join(lines) + "\n"


def _value(report: dict, key: str) -> float:
    if key == "steps":
        return float(report["run"]["steps"])
    source = "depth" if key in ("abs_rel", "a1") else "pose"
    value = report[source]["trained"].get(key)
    return math.nan if value is None else float(value)


def paired_markdown(runs: dict, seeds: list[int]) -> str:
    """Every variant against BASELINE_VARIANT, paired by seed (``runs[variant][i]`` is the run of
    ``seeds[i]``): variant minus default, mean +- standard error, t against the two-sided 95 %
    value and the seeds where the variant is better (for steps: more, study.HIGHER_IS_BETTER)."""
    from experiments import study

    table = {}
    for variant, reports in runs.items():
        table[variant] = {}
        for key in ("steps", *KEYS):
            by_seed = {seed: _value(r, key) for seed, r in zip(seeds, reports)}
            by_seed = {seed: v for seed, v in by_seed.items() if math.isfinite(v)}
            if by_seed:
                table[variant][key] = study.Summary(float(np.mean(list(by_seed.values()))), math.nan,
                                                    len(by_seed), list(by_seed.values()), list(by_seed))
    others = [v for v in runs if v != BASELINE_VARIANT and table.get(v)]
    if not table.get(BASELINE_VARIANT) or not others:
        return ""
    lines = [f"Paired by seed, each variant minus `{BASELINE_VARIANT}` (the demo's default): mean +- standard error "
             "(t, seeds where the variant is better); **bold** where |t| exceeds the two-sided 95 % value.", "",
             "| variant | steps | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 2) + "|"]
    for variant in others:
        cells = []
        for key in ("steps", *KEYS):
            result = (study.paired_comparison(table, BASELINE_VARIANT, variant, key)
                      if key in table[variant] and key in table[BASELINE_VARIANT] else None)
            if result is None:
                cells.append("-")
                continue
            digits = 0 if key == "steps" else 4
            cell = (f"{result.mean:+.{digits}f} +- {result.se:.{digits}f} (t {result.t:+.2f}, "
                    f"{result.better}/{result.n})")
            cells.append(f"**{cell}**" if result.significant else cell)
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_curves(runs: dict, seeds: list[int], path: Path) -> None:
    """Held-out abs_rel against the step, one line per run, one colour per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for index, (variant, reports) in enumerate(runs.items()):
        for seed, report in zip(seeds, reports):
            points = [(e["step"], e["eval/abs_rel"]) for e in report.get("evaluations", []) if "eval/abs_rel" in e]
            if points:
                ax.plot(*zip(*points), color=f"C{index}", marker=".", alpha=0.8,
                        label=variant if seed == seeds[0] else None)
    if runs and any(runs.values()):
        baseline = next(r for reports in runs.values() for r in reports)["depth"]["baseline"]["abs_rel"]
        ax.axhline(baseline, color="grey", linestyle="--", label="constant depth")
    ax.set_xlabel("step")
    ax.set_ylabel("held-out abs_rel")
    ax.set_title(f"hrjax demo, seeds {seeds}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(out: Path, runs: dict, seeds: list[int], minutes: float) -> None:
    (out / "summary.json").write_text(json.dumps(runs, indent=1) + "\n")
    paired = paired_markdown(runs, seeds)
    (out / "summary.md").write_text(f"# `hrjax demo --minutes {minutes:g}`, seeds {seeds}\n\n" + summarize(runs)
                                    + ("\n" + paired if paired else ""))
    plot_curves(runs, seeds, out / "curves.png")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(DEFAULT_VARIANTS))
    parser.add_argument("--out", default="docs/results/demo")
    parser.add_argument("--report-only", action="store_true", help="rewrite the summary from the finished runs")
    args = parser.parse_args(argv)
    out = Path(args.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    if args.report_only:
        reports = {(v, s): out / "runs" / v / f"seed{s}" / "report.json" for v in args.variants for s in args.seeds}
        missing = [str(path) for path in reports.values() if not path.exists()]
        if missing:
            print(f"demo_repeat: not finished: {', '.join(missing)}", file=sys.stderr)
            return 2
        runs = {v: [json.loads(reports[v, s].read_text()) for s in args.seeds] for v in args.variants}
        write_report(out, runs, args.seeds, args.minutes)
    else:
        runs = {variant: [] for variant in args.variants}
        for seed_index, seed in enumerate(args.seeds):
            for variant in args.variants:
                runs[variant].append(run_demo(out, variant, seed, args.minutes))
                # the seeds whose runs are in: every variant has the earlier seeds, some this one
                done = {v: r for v, r in runs.items() if r}
                write_report(out, done, args.seeds[:seed_index + 1], args.minutes)
    print((out / "summary.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
