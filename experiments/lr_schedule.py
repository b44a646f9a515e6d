"""The demo's constant learning rate against a schedule that anneals over the run's budget,
paired by seed, each trained to several step budgets as separate runs.

    python -m experiments.lr_schedule [--seeds 0 1 2] [--steps 1000 3000] [--schedules constant cosine]
                                      [--eval-every 250] [--out docs/results/lr_schedule] [--set KEY=VALUE ...]

Every run is the demo's config (``cpu_tiny``: M = 2 + 6-DoF augmentation, quarter-width networks at
64x192, ``hrjax demo``'s rate 5e-4) with ``optim.schedule`` set, trained to ``train.num_steps`` =
its budget (a schedule anneals over its own run's budget), with a held-out evaluation every
``--eval-every`` steps and at the end (``experiments.study``: runs in ``OUT/runs/synthetic/<schedule>_<steps>/seed<S>``,
resumed from their checkpoints when interrupted, appended to ``OUT/results.json`` when finished
and skipped when the command is repeated).

``OUT/lr_schedule.md``, rewritten after every run: per seed, the final held-out abs_rel of each
schedule at each budget, the longest budget minus the shortest (the target: no late degradation,
<= 0 on every seed) and each schedule minus the constant rate at every budget; then the paired
differences of the headline metrics (mean +- standard error, t, seeds better). The study's own
tables and plots per budget are ``OUT/results_synthetic_<steps>.md`` and ``.png``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from experiments import study
from experiments.study import Row
from hrjax.choices import LR_SCHEDULES
from hrjax.commands.demo import DEMO_OVERRIDES

WORLD = "synthetic"
BASE_CONFIG = "cpu_tiny"
BASELINE = "constant"
KEYS = ("abs_rel", "a1", "rpe_trans", study.LAST_TWO)


def row_name(schedule: str, steps: int) -> str:
    return f"{schedule}_{steps}"


def make_rows(schedules, budgets) -> dict[str, Row]:
    return {row_name(s, n): Row(row_name(s, n), (f"optim.schedule={s}",),
                                f"{s} rate over a {n}-step budget") for n in budgets for s in schedules}


def _cell(value: float | None, signed: bool = False) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:+.4f}" if signed else f"{value:.4f}"


def report(results: list[dict], schedules, budgets, seeds) -> str:
    """The markdown of OUT/lr_schedule.md."""
    budgets = sorted(budgets)
    first, last = budgets[0], budgets[-1]
    others = [s for s in schedules if s != BASELINE]

    def abs_rel(schedule, steps, seed):
        entry = study.finished_entry(results, row_name(schedule, steps), seed, WORLD, steps)
        return None if entry is None else study._value(entry, "abs_rel")

    lines = [f"# Learning-rate schedule: `{BASE_CONFIG}` + `{' '.join(DEMO_OVERRIDES)}`, seeds {list(seeds)}", "",
             f"Final held-out abs_rel (lower is better). `{last} - {first}`: the longer run minus the shorter "
             "(<= 0: no late degradation); `S - constant`: the schedule minus the constant rate at one budget.", ""]
    head = [f"{s} {n}" for s in schedules for n in budgets]
    if len(budgets) > 1:
        head += [f"{s} {last} - {first}" for s in schedules]
    head += [f"{s} - constant @ {n}" for s in others if BASELINE in schedules for n in budgets]
    lines += ["| seed | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    held = {s: 0 for s in schedules}
    counted = {s: 0 for s in schedules}
    for seed in seeds:
        cells = [_cell(abs_rel(s, n, seed)) for s in schedules for n in budgets]
        if len(budgets) > 1:
            for s in schedules:
                a, b = abs_rel(s, first, seed), abs_rel(s, last, seed)
                cells.append(_cell(None if a is None or b is None else b - a, signed=True))
                if a is not None and b is not None:
                    counted[s] += 1
                    held[s] += b <= a
        for s in others if BASELINE in schedules else ():
            for n in budgets:
                a, b = abs_rel(BASELINE, n, seed), abs_rel(s, n, seed)
                cells.append(_cell(None if a is None or b is None else b - a, signed=True))
        lines.append(f"| {seed} | " + " | ".join(cells) + " |")
    if len(budgets) > 1:
        lines += ["", "No late degradation (abs_rel at " f"{last} <= at {first}): " + ", ".join(
            f"`{s}` {held[s]}/{counted[s]} seeds" for s in schedules) + "."]

    if BASELINE in schedules and others:
        lines += ["", "Paired by seed, schedule minus constant at the same budget: mean +- standard error "
                  "(t, seeds where the schedule is better); **bold** where |t| exceeds the two-sided 95 % value.",
                  "", "| budget | schedule | " + " | ".join(KEYS) + " |", "|---" * (len(KEYS) + 2) + "|"]
        for n in budgets:
            names = [row_name(s, n) for s in schedules]
            table = study.summarize(results, names, WORLD, n)
            for s in others:
                a, b = row_name(BASELINE, n), row_name(s, n)
                cells = []
                for key in KEYS:
                    paired = (study.paired_comparison(table, a, b, key)
                              if a in table and b in table and key in table[a] and key in table[b] else None)
                    if paired is None:
                        cells.append("-")
                        continue
                    cell = f"{paired.mean:+.4f} +- {paired.se:.4f} (t {paired.t:+.2f}, {paired.better}/{paired.n})"
                    cells.append(f"**{cell}**" if paired.significant else cell)
                lines.append(f"| {n} | `{s}` | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_reports(out: Path, results: list[dict], schedules, budgets, seeds) -> None:
    (out / "lr_schedule.md").write_text(report(results, schedules, budgets, seeds))
    for n in budgets:
        rows = make_rows(schedules, [n])
        compare = [(row_name(BASELINE, n), row_name(s, n)) for s in schedules if s != BASELINE]
        study.write_report(out, results, rows, WORLD, n, compare if BASELINE in schedules else (),
                           f"Learning-rate schedule, {n} steps")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], metavar="S")
    parser.add_argument("--steps", nargs="+", type=int, default=[1000, 3000], metavar="N",
                        help="step budgets, each a separate run (default 1000 3000)")
    parser.add_argument("--schedules", nargs="+", choices=LR_SCHEDULES, default=[BASELINE, "cosine"])
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--out", default="docs/results/lr_schedule", metavar="DIR")
    parser.add_argument("--set", dest="overrides", nargs="+", default=[], metavar="KEY=VALUE",
                        help="extra overrides for every run (after the demo's)")
    parser.add_argument("--report-only", action="store_true", help="rewrite the tables and plots only")
    args = parser.parse_args(argv)

    out = Path(args.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    rows = make_rows(args.schedules, args.steps)
    results = study.load_results(out)
    # Seed by seed, so that a partial study already holds complete pairs.
    todo = [(seed, n, s) for seed in args.seeds for n in args.steps for s in args.schedules]
    for index, (seed, n, schedule) in enumerate([] if args.report_only else todo, 1):
        name = row_name(schedule, n)
        label = f"[{index}/{len(todo)}] {schedule} {n} steps seed {seed}"
        if study.finished_entry(results, name, seed, WORLD, n) is not None:
            print(f"{label}: done, skipped", flush=True)
            continue
        print(f"{label}: training", flush=True)
        entry = study.run_one(rows[name], seed, WORLD, n, out, base_config=BASE_CONFIG,
                              base_overrides=[*DEMO_OVERRIDES, *args.overrides], eval_every=args.eval_every)
        results = study.load_results(out) + [entry]
        study.save_results(out, results)
        print(f"{label}: {entry['seconds'] / 60:.1f} min, abs_rel {study._value(entry, 'abs_rel'):.4f}", flush=True)
        write_reports(out, results, args.schedules, args.steps, args.seeds)
    write_reports(out, results, args.schedules, args.steps, args.seeds)
    print(f"results: {out / 'results.json'}; table: {out / 'lr_schedule.md'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
