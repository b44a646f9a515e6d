"""The paper's Table III ablation at CPU scale, with error bars over seeds.

    python -m experiments.ablation --rows ROW [ROW ...] --seeds S [S ...] [--steps N] [--out DIR]
                                   [--world synthetic|kitti06]

Each row is one config, everything else equal (data, steps, learning rate, seeds); results go to
``DIR/results.json`` (one entry per run: row, seed, world, steps, seconds, depth {abs_rel, sq_rel,
rmse, a1}, pose {rpe_trans, rpe_rot, snippet_ate} of the last PoseNet level), with a markdown
table, bars with error bars and held-out curves beside it (``experiments.study``). A finished
run is skipped when the command is repeated, an interrupted one resumes from its checkpoint.

Scale: the shipped config ``cpu_ablation`` (64x192, quarter-width networks, 1000 steps), chosen
so that Table III's seven rows (31 runs: five rows at 5 seeds, two at 3) fit in about three hours
on a 2-core CPU; see docs/results.md. World ``kitti06`` trains on the 51 real frames at the same
size.

A row sets only what it names: the rest (the augmentation of ``augmentation``, the loss weights
of every row) is hrjax's defaults of the commit that runs it, and results.json keeps each run's
overrides, not those defaults. ``augmentation`` is hrjax's augmentation as it stands (6-DoF,
relative units, alpha_4 = 2, w_q = -3 in docs/results.md's studies); the official recipe is
``official_augmentation``.
"""

from __future__ import annotations

import sys

from experiments.study import Row, main
from hrjax.configs import ABSOLUTE_TRANSLATION, OFFICIAL_DEFAULT_SCHEDULE

AUGMENT = ("augment.enabled=true",)
# Every piece of the official augmentation recipe (img_aug2, augmentation_loss,
# compute_aug_loss_inv, PoseNetPWC2 and train.py's defaults) on hrjax's default objective:
# sharpened depth, collision mask, 4x4 H2, Gaussian padding, the inverse chain with the negated
# label, per-component translation and Euler distances, w_t = 0 / w_r = -2.5, alpha_4 = 1,
# rotation only, a coin per batch at 0.5 from the first step.
OFFICIAL_AUGMENTATION = (
    *AUGMENT, "augment.sharpen_depth=true", "augment.collision_mask=true", "augment.dilation_4x4=true",
    "augment.padding=gauss", "augment.inverse_chain=true", "augment.inverse_label=negated",
    "loss.augment_translation_distance=component_mean", "loss.augment_rotation_distance=euler",
    "model.w_t_init=0", "model.w_q_init=-2.5", "loss.augment_weight=1.0", *OFFICIAL_DEFAULT_SCHEDULE,
)
ROWS = {row.name: row for row in [
    Row("single_posenet", ("model.num_pose_nets=1", "augment.enabled=false"), "M = 1"),
    Row("all_depth_all_pose", ("model.num_pose_nets=2", "loss.stop_depth_coarse=false", "augment.enabled=false"),
        "M = 2, depth gradients from every level (no stop_D)"),
    Row("stop_depth", ("model.num_pose_nets=2", "loss.stop_depth_coarse=true", "augment.enabled=false"),
        "M = 2, stop_D on the coarse level"),
    Row("augmentation", ("model.num_pose_nets=2", "loss.stop_depth_coarse=true", *AUGMENT),
        "stop_depth + 6-DoF pose augmentation (the full method)"),
    Row("three_posenets", ("model.num_pose_nets=3", "loss.stop_depth_coarse=true", *AUGMENT),
        "M = 3 + augmentation"),
    Row("augmentation_absolute", ("model.num_pose_nets=2", "loss.stop_depth_coarse=true", *AUGMENT,
                                  *ABSOLUTE_TRANSLATION),
        "the full method with the official absolute translation ranges"),
    Row("paper_order", ("model.num_pose_nets=2", "loss.stop_depth_coarse=true", *AUGMENT,
                        "loss.compose_order=paper"),
        "the full method with the paper's literal composition T^r_m T_m"),
    Row("official_augmentation", ("model.num_pose_nets=2", "loss.stop_depth_coarse=true", *OFFICIAL_AUGMENTATION,
                                  "augment.translation=false"),
        "stop_depth + the official code's augmentation recipe (rotation only)"),
    Row("official_augmentation_6dof", ("model.num_pose_nets=2", "loss.stop_depth_coarse=true",
                                       *OFFICIAL_AUGMENTATION, "augment.translation=true"),
        "the official recipe with hrjax's 6-DoF relative translations"),
    Row("equilibrium_weights", ("model.num_pose_nets=2", "loss.stop_depth_coarse=true", *AUGMENT,
                                "model.w_t_init=-4", "model.w_q_init=-5"),
        "the full method with w_t, w_q started near their logged equilibrium"),
]}
# The steps of Table III, each against the row before it.
COMPARE = [("single_posenet", "all_depth_all_pose"), ("all_depth_all_pose", "stop_depth"),
           ("stop_depth", "augmentation"), ("augmentation", "three_posenets"),
           ("augmentation", "augmentation_absolute"), ("augmentation", "paper_order"),
           ("stop_depth", "official_augmentation"), ("stop_depth", "official_augmentation_6dof"),
           ("stop_depth", "equilibrium_weights"), ("augmentation", "official_augmentation")]

if __name__ == "__main__":
    sys.exit(main(
        sys.argv[1:], ROWS,
        description="Table III at CPU scale",
        base_config="cpu_ablation",
        base_overrides=[],
        default_steps=1000, default_seeds=(0, 1, 2, 3, 4), default_out="docs/results/ablation",
        compare=COMPARE,
    ))
