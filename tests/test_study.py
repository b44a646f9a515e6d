"""The studies' plumbing (experiments/study.py, ablation.py, stability.py, lr_schedule.py,
demo_repeat.py): every row builds, a run writes its results.json entry with its machine, a
repeated command skips finished runs, the reports pair rows by seed; the kitti06 world stages
the real KITTI frames and its baselines reproduce the numbers quoted for them."""

from __future__ import annotations

import dataclasses
import json

import pytest

from benchmarks.timing import machine
from experiments import ablation, ablation_levels, lr_schedule, stability, study
from hrjax.config import load_config, to_dict

@pytest.mark.parametrize("module, base", [(ablation, "cpu_ablation"),
                                          (stability, "cpu_tiny")])
def test_every_row_builds_a_valid_config(module, base, tmp_path):
    configs = {name: load_config(base, [*study.world_overrides("synthetic", tmp_path), *row.overrides])
               for name, row in module.ROWS.items()}
    assert len({json.dumps(to_dict(c), sort_keys=True) for c in configs.values()}) == len(configs)  # all differ


def test_every_demo_variant_is_a_distinct_valid_demo_config():
    from experiments import demo_repeat
    from hrjax.commands.demo import DEMO_OVERRIDES

    configs = {name: load_config("cpu_demo", [*DEMO_OVERRIDES, *overrides])
               for name, overrides in demo_repeat.VARIANTS.items()}
    assert len({json.dumps(to_dict(c), sort_keys=True) for c in configs.values()}) == len(configs)
    assert configs["augmentation_on"].augment.enabled and not configs["augmentation_off"].augment.enabled
    # with augmentation the demo trains cpu_tiny, the paper's method; without it, the default
    tiny, default = load_config("cpu_tiny", DEMO_OVERRIDES), load_config("cpu_demo", DEMO_OVERRIDES)
    assert dataclasses.replace(configs["augmentation_on"], name="cpu_tiny", description=tiny.description) == tiny
    assert dataclasses.replace(configs["augmentation_off"], description=default.description) == default
    assert (configs["off_96x288"].data.height, configs["off_96x288"].data.width) == (96, 288)


def _demo_report(steps, abs_rel, rpe_trans, curve):
    metrics = {"a1": 0.8, "rpe_rot": 0.2, "snippet_ate": 0.02}
    return {"run": {"steps": steps},
            "depth": {"trained": {"abs_rel": abs_rel, "a1": metrics["a1"]}, "baseline": {"abs_rel": 0.435, "a1": 0.29}},
            "pose": {"trained": {"rpe_trans": rpe_trans, "rpe_rot": metrics["rpe_rot"],
                                 "snippet_ate": metrics["snippet_ate"]},
                     "baseline": {"rpe_trans": 1.0, "rpe_rot": 0.49, "snippet_ate": 1.07}},
            "evaluations": [{"step": 250 * i, "eval/abs_rel": v} for i, v in enumerate(curve)],
            "lowest": {"step": 250, "eval/abs_rel": min(curve)}}


def test_demo_study_pairs_each_variant_with_the_default_by_seed(tmp_path):
    from experiments import demo_repeat

    # seeds 3, 5, 7; the variant is better in abs_rel on seeds 3 and 5 (by 0.01, 0.03) and worse on
    # 7 (by 0.02): mean -0.0067, differences' sd 0.0252, standard error 0.01453, t -0.46
    default = [_demo_report(1500, a, 0.05, [0.43, 0.2, a]) for a in (0.15, 0.16, 0.14)]
    variant = [_demo_report(1200 + d, a, r, [0.43, 0.25, a])
               for d, a, r in ((0, 0.14, 0.08), (10, 0.13, 0.09), (20, 0.16, 0.07))]
    runs = {"augmentation_on": variant, demo_repeat.BASELINE_VARIANT: default}
    text = demo_repeat.paired_markdown(runs, [3, 5, 7])
    (row,) = [line for line in text.splitlines() if line.startswith("| augmentation_on |")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "**-290 +- 6 (t -50.23, 0/3)**"  # steps: 300, 290, 280 fewer (sd 10); more is better
    assert cells[2] == "-0.0067 +- 0.0145 (t -0.46, 2/3)"  # abs_rel: not bold, |t| < 4.30
    assert cells[4] == "**+0.0300 +- 0.0058 (t +5.20, 0/3)**"  # rpe_trans worse by 0.03, 0.04, 0.02
    assert demo_repeat.paired_markdown({demo_repeat.BASELINE_VARIANT: default}, [3, 5, 7]) == ""

    out = tmp_path / "demo"
    for variant_name, reports in runs.items():
        for seed, report in zip([3, 5, 7], reports):
            path = out / "runs" / variant_name / f"seed{seed}" / "report.json"
            path.parent.mkdir(parents=True)
            path.write_text(json.dumps(report))
    args = ["--seeds", "3", "5", "7", "--variants", "augmentation_on", "augmentation_off", "--out", str(out)]
    assert demo_repeat.main([*args, "--report-only"]) == 0
    assert (out / "curves.png").stat().st_size > 0 and "| augmentation_on |" in (out / "summary.md").read_text()
    assert json.loads((out / "summary.json").read_text()) == runs
    (out / "runs" / "augmentation_on" / "seed7" / "report.json").unlink()
    assert demo_repeat.main([*args, "--report-only"]) == 2  # an unfinished run, named, trains nothing


def test_ablation_rows_are_the_issue_s_table():
    assert list(ablation.ROWS) == ["single_posenet", "all_depth_all_pose", "stop_depth", "augmentation",
                                   "three_posenets", "augmentation_absolute", "paper_order",
                                   "official_augmentation", "official_augmentation_6dof", "equilibrium_weights"]
    base = "cpu_ablation"
    cfg = {n: load_config(base, r.overrides) for n, r in ablation.ROWS.items()}
    assert cfg["single_posenet"].model.num_pose_nets == 1 and not cfg["single_posenet"].augment.enabled
    assert not cfg["all_depth_all_pose"].loss.stop_depth_coarse and cfg["stop_depth"].loss.stop_depth_coarse
    assert cfg["augmentation"].augment.enabled and cfg["three_posenets"].model.num_pose_nets == 3
    assert cfg["augmentation_absolute"].augment.translation_units == "absolute"
    assert cfg["paper_order"].loss.compose_order == "paper"
    # The augmentation study: the official recipe differs from the default row in every piece
    # of the official code and in nothing else but rotation-only; its 6-DoF twin only in that.
    default, official = cfg["augmentation"], cfg["official_augmentation"]
    assert (official.augment.sharpen_depth, official.augment.collision_mask, official.augment.dilation_4x4,
            official.augment.padding, official.augment.inverse_chain, official.augment.inverse_label,
            official.augment.translation, official.augment.probability, official.augment.start_fraction) == (
        True, True, True, "gauss", True, "negated", False, 0.5, 0.0)
    assert (official.loss.augment_translation_distance, official.loss.augment_rotation_distance,
            official.loss.augment_weight, official.model.w_t_init, official.model.w_q_init) == (
        "component_mean", "euler", 1.0, 0.0, -2.5)
    assert official.data == default.data and official.optim == default.optim and official.train == default.train
    assert dataclasses.replace(official.loss, augment_translation_distance="norm", augment_rotation_distance="quaternion",
                               augment_weight=default.loss.augment_weight) == default.loss
    six = cfg["official_augmentation_6dof"]
    assert six.augment == dataclasses.replace(official.augment, translation=True) and six.loss == official.loss
    equilibrium = cfg["equilibrium_weights"]
    assert (equilibrium.model.w_t_init, equilibrium.model.w_q_init) == (-4.0, -5.0)
    assert dataclasses.replace(equilibrium.model, w_t_init=0.0, w_q_init=-3.0) == default.model
    assert equilibrium.augment == default.augment and equilibrium.loss == default.loss


@pytest.mark.integration  # a tiny training run
def test_a_run_is_recorded_once_and_skipped_when_repeated(tmp_path, capsys):
    # The full method's row: on cpu_test it is cpu_test itself, so its step is the one the
    # suite's other cpu_test trainers traced and compiled (the trace and compilation caches).
    out = tmp_path / "study"
    args = ["--rows", "augmentation", "--seeds", "0", "--steps", "2", "--eval-every", "1", "--out", str(out)]
    assert ablation_main(args) == 0
    results = json.loads((out / "results.json").read_text())
    assert len(results) == 1
    entry = results[0]
    assert (entry["row"], entry["seed"], entry["world"], entry["steps"]) == ("augmentation", 0, "synthetic", 2)
    assert set(entry["depth"]) == {"abs_rel", "sq_rel", "rmse", "a1"}
    assert {"rpe_trans", "rpe_rot", "snippet_ate"} <= set(entry["pose"]) and entry["seconds"] > 0
    assert [c["step"] for c in entry["curve"]] == [0, 1, 2]
    assert entry["machines"] == [machine()]
    assert (out / "results_synthetic_2.md").is_file() and (out / "results_synthetic_2.png").is_file()
    capsys.readouterr()
    assert ablation_main(args) == 0
    assert "done, skipped" in capsys.readouterr().out
    assert len(json.loads((out / "results.json").read_text())) == 1
    # Every PoseNet level of the finished M = 2 run, from its checkpoint: the last level is the
    # pose the study scored.
    assert ablation_levels.main(["--out", str(out)]) == 0
    (levels,) = json.loads((out / "levels_synthetic.json").read_text())
    assert (levels["row"], levels["seed"], levels["step"]) == ("augmentation", 0, 2)
    assert set(levels["levels"]) == {"1", "2"}
    for key in ("rpe_trans", "rpe_rot"):
        assert levels["levels"]["2"][key] == pytest.approx(entry["pose"][key], rel=1e-6)
    assert levels["levels"]["1"] != levels["levels"]["2"]


def ablation_main(args) -> int:
    return study.main(args, ablation.ROWS, description="test", base_config="cpu_test", base_overrides=[],
                      default_steps=2, default_seeds=(0,), default_out="unused", compare=ablation.COMPARE)


def test_lr_schedule_rows_are_the_demo_at_each_schedule_and_budget(tmp_path):
    rows = lr_schedule.make_rows(["constant", "cosine"], [1000, 3000])
    assert list(rows) == ["constant_1000", "cosine_1000", "constant_3000", "cosine_3000"]
    demo = load_config("cpu_tiny", lr_schedule.DEMO_OVERRIDES)
    for name, row in rows.items():
        config = load_config(lr_schedule.BASE_CONFIG, [*lr_schedule.DEMO_OVERRIDES,
                                                      *study.world_overrides("synthetic", tmp_path), *row.overrides])
        assert config.optim == dataclasses.replace(demo.optim, schedule=name.split("_")[0])
        assert config.optim.learning_rate == 5e-4 and config.model == demo.model and config.augment == demo.augment
        assert (config.data.height, config.data.width, config.model.num_pose_nets) == (64, 192, 2)


def test_lr_schedule_table_pairs_the_schedules_by_seed_and_the_budgets_by_run():
    def entry(schedule, steps, seed, abs_rel):
        return {"row": f"{schedule}_{steps}", "seed": seed, "world": "synthetic", "steps": steps,
                "depth": {"abs_rel": abs_rel}, "pose": {}}

    finals = {("constant", 1000): [0.165, 0.170, 0.160], ("constant", 3000): [0.199, 0.180, 0.150],
              ("cosine", 1000): [0.150, 0.160, 0.155], ("cosine", 3000): [0.140, 0.150, 0.150]}
    results = [entry(s, n, seed, v) for (s, n), values in finals.items() for seed, v in enumerate(values)]
    lines = lr_schedule.report(results, ["constant", "cosine"], [1000, 3000], [0, 1, 2]).splitlines()
    assert ("| seed | constant 1000 | constant 3000 | cosine 1000 | cosine 3000 | constant 3000 - 1000 | "
            "cosine 3000 - 1000 | cosine - constant @ 1000 | cosine - constant @ 3000 |") in lines
    assert "| 0 | 0.1650 | 0.1990 | 0.1500 | 0.1400 | +0.0340 | -0.0100 | -0.0150 | -0.0590 |" in lines
    assert "No late degradation (abs_rel at 3000 <= at 1000): `constant` 1/3 seeds, `cosine` 3/3 seeds." in lines
    # cosine - constant at 1000: -0.015, -0.010, -0.005: -0.0100 +- 0.0029, t = -3.46 < 4.30
    assert any(line.startswith("| 1000 | `cosine` | -0.0100 +- 0.0029 (t -3.46, 3/3) |") for line in lines)
    # a seed without its runs yet is a row of dashes, not an error
    partial = lr_schedule.report(results[:3], ["constant", "cosine"], [1000, 3000], [0, 1])
    assert "| 1 | 0.1700 | - | - | - | - | - | - | - |" in partial.splitlines()


def test_curve_markdown_takes_median_and_range_over_seeds_once_per_step():
    def entry(row, seed, values):
        curve = [{"step": 0, "eval/rpe_trans": 9.0}]  # untrained: not a column
        curve += [{"step": 10 * (i + 1), "eval/rpe_trans": v} for i, v in enumerate(values)]
        return {"row": row, "seed": seed, "world": "synthetic", "steps": 20, "curve": curve}

    results = [entry("a", 0, [1.0, 0.5]), entry("a", 1, [3.0, 0.1]), entry("a", 2, [2.0, 0.2]),
               entry("b", 0, [0.7, 0.6]), entry("a", 0, [5.0, 5.0]) | {"steps": 30}]
    results[0]["curve"].insert(2, {"step": 10, "eval/rpe_trans": 1.0})  # a resumed run logs step 10 twice
    text = study.curve_markdown(results, ["a", "b", "c"], "synthetic", 20, "rpe_trans")
    lines = text.splitlines()
    assert lines[2] == "| row | step 10 | step 20 |"
    assert lines[4] == "| `a` | 2.000 [1.000, 3.000] | 0.200 [0.100, 0.500] |"
    assert lines[5] == "| `b` | 0.700 [0.700, 0.700] | 0.600 [0.600, 0.600] |"
    assert len(lines) == 6  # no line for "c", which has no runs
    assert study.curve_markdown(results, ["c"], "synthetic", 20, "rpe_trans") == ""


def test_markdown_compares_rows_paired_by_seed_against_the_t_distribution():
    def entry(row, seed, abs_rel):
        return {"row": row, "seed": seed, "world": "synthetic", "steps": 20,
                "depth": {"abs_rel": abs_rel}, "pose": {}}

    results = [entry("a", 0, 0.10), entry("a", 1, 0.20), entry("a", 2, 0.30),
               entry("b", 0, 0.11), entry("b", 1, 0.21), entry("b", 2, 0.32),
               entry("c", 0, 0.50), entry("c", 1, 0.70),
               entry("d", 0, 0.05), entry("d", 1, 0.151), entry("d", 2, 0.249)]
    table = study.summarize(results, list("abcd"), "synthetic", 20)
    rows = {n: study.Row(n, (), n) for n in "abcd"}
    text = study.markdown(table, "synthetic", 20, rows, compare=[("a", "b"), ("a", "c"), ("a", "d")])
    lines = text.splitlines()
    cells = {line.split(" | ")[0]: (line.split(" | ")[1], lines[i + 1].split(" | ")[1])
             for i, line in enumerate(lines) if "` -> `" in line}
    # a -> b: differences 0.01, 0.01, 0.02: mean 0.0133, SE 0.0033, t = 4.00 below t(0.975, 2) =
    # 4.303, so not bold (two standard errors would have called it); b is worse on every seed.
    # Detectable with 80 % power: (4.303 + t(0.8, 2) = 1.061) x 0.0033 = 0.0179.
    assert cells["| `a` -> `b`"] == ("+0.0133 +- 0.0033 (t +4.00, 0/3 better)", "0.0179")
    # a -> c over the shared seeds 0 and 1 only: +0.45 +- 0.05, t = 9.0 < t(0.975, 1) = 12.71.
    assert cells["| `a` -> `c`"][0] == "+0.4500 +- 0.0500 (t +9.00, 0/2 better)"
    # a -> d: -0.050, -0.049, -0.051: t = -86.6, better (lower abs_rel) on all three seeds.
    assert cells["| `a` -> `d`"][0] == "**-0.0500 +- 0.0006 (t -86.60, 3/3 better)**"
    a_row = next(line for line in lines if line.startswith("| `a` |"))
    assert "0.2000 +- 0.1000 [0.2000]" in a_row  # mean +- std [median]


def test_headline_pose_metric_averages_the_last_two_evaluations_and_failures_are_counted():
    def entry(seed, snippet_ates, rpe_trans):
        curve = [{"step": 0, "eval/snippet_ate": 9.0}]
        curve += [{"step": 250 * (i + 1), "eval/snippet_ate": v} for i, v in enumerate(snippet_ates)]
        return {"row": "a", "seed": seed, "world": "synthetic", "steps": 1000, "curve": curve,
                "depth": {}, "pose": {"rpe_trans": rpe_trans, "snippet_ate": snippet_ates[-1]}}

    results = [entry(0, [0.4, 0.3, 0.2, 0.1], 0.2), entry(1, [0.4, 0.3, 0.6, 0.8], 0.7)]
    table = study.summarize(results, ["a"], "synthetic", 1000)
    assert table["a"][study.LAST_TWO].values == pytest.approx([0.15, 0.7])  # steps 750 and 1000
    assert table["a"]["snippet_ate"].values == pytest.approx([0.1, 0.8])
    assert study.failures(results) == 1  # RPE translation above 0.5 m
    assert study.failures(results[:1]) == 0


def test_a_flat_depth_net_counts_as_a_depth_collapse_even_when_the_pose_learned():
    def entry(seed, abs_rel, rpe_trans):
        return {"row": "a", "seed": seed, "world": "synthetic", "steps": 1000, "curve": [],
                "depth": {"abs_rel": abs_rel}, "pose": {"rpe_trans": rpe_trans}}

    # seed 1: the constant-depth error with a learned pose (equilibrium_weights, seed 1)
    results = [entry(0, 0.16, 0.1), entry(1, 0.4354, 0.18), entry(2, 0.4354, 0.92)]
    assert study.depth_collapses(results) == 2 and study.failures(results) == 1
    table = study.summarize(results, ["a"], "synthetic", 1000)
    rows = {"a": study.Row("a", (), "a row")}
    text = study.markdown(table, "synthetic", 1000, rows, failed={"a": 1}, collapsed={"a": 2})
    assert "| row | seeds | failures | depth collapses | abs_rel |" in text
    assert "| `a` | 3 | 1 | 2 | " in text


def test_the_report_names_each_run_s_machines_and_the_runs_that_moved_between_them():
    def entry(row, seed, machines):
        return {"row": row, "seed": seed, "machines": machines}

    zen3 = "AMD EPYC, family 25 model 1 (AVX2 yes, AVX-512 no)"
    zen4 = "AMD EPYC, family 25 model 17 (AVX2 yes, AVX-512 yes)"
    text = study.machines_markdown([entry("a", 0, [zen3]), entry("a", 1, [zen3, zen4]), entry("b", 0, [zen4])])
    assert f"- {zen3}: 2 runs (a seed 0, a seed 1)" in text
    assert f"- {zen4}: 2 runs (a seed 1, b seed 0)" in text
    assert "- resumed on another machine: a seed 1" in text
    assert "resumed" not in study.machines_markdown([entry("a", 0, [zen4]), entry("a", 1, [zen4])])
    assert study.machines_markdown([{"row": "a", "seed": 0}]) == ""  # results from before the field
    # a run's attempts: resumed on the same machine, then on another, then back
    assert study.with_machine([], zen3) == [zen3]
    assert study.with_machine([zen3], zen3) == [zen3]
    assert study.with_machine([zen3], zen4) == [zen3, zen4]
    assert study.with_machine([zen3, zen4], zen3) == [zen3, zen4, zen3]


def test_results_written_with_the_old_pose_key_read_under_hrjax_s_name(tmp_path):
    """Studies before the rename wrote the 5-frame ATE as ``ate_5frame``: their results.json
    reads with ``snippet_ate`` (hrjax.eval's name), so their tables and resumes still work."""
    old = {"row": "a", "seed": 0, "world": "synthetic", "steps": 1000, "curve": [], "depth": {},
           "pose": {"rpe_trans": 0.1, "ate_5frame": 0.25}}
    new = {**old, "seed": 1, "pose": {"rpe_trans": 0.2, "snippet_ate": 0.35}}
    study.save_results(tmp_path, [old, new])
    loaded = study.load_results(tmp_path)
    assert [e["pose"] for e in loaded] == [{"rpe_trans": 0.1, "snippet_ate": 0.25},
                                           {"rpe_trans": 0.2, "snippet_ate": 0.35}]
    table = study.summarize(loaded, ["a"], "synthetic", 1000)
    assert table["a"]["snippet_ate"].values == pytest.approx([0.25, 0.35])


def test_kitti06_world_and_its_baselines(kitti_samples, tmp_path, monkeypatch):
    """51 real frames of KITTI odometry 06 (a straight 59.9 m drive): constant velocity along the
    optical axis scores ATE 0.057 m, RPE 0.026 m / 0.08 deg after a 7-DoF alignment."""
    monkeypatch.setenv("HRJAX_KITTI_SAMPLES", str(kitti_samples))
    root = study.stage_kitti06(tmp_path)
    assert len(list((root / "sequences/06/image_0").glob("*.png"))) == 51
    config = load_config("cpu_tiny", study.world_overrides("kitti06", tmp_path))
    assert config.data.dataset == "kitti_odom" and config.data.eval_sequence == "06"
    baselines = study.kitti06_baselines(tmp_path)
    assert baselines["constant_velocity"]["ate"] == pytest.approx(0.0574, abs=5e-4)
    assert baselines["constant_velocity"]["rpe_trans"] == pytest.approx(0.0265, abs=5e-4)
    assert baselines["constant_velocity"]["rpe_rot"] == pytest.approx(0.080, abs=1e-3)
    assert baselines["zero_motion"]["ate"] > 10 * baselines["constant_velocity"]["ate"]
