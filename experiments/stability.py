"""Why the demo's training collapsed, one factor at a time (held-out metrics over seeds).

    python -m experiments.stability --rows ROW [ROW ...] --seeds S [S ...] [--steps N] [--out DIR]

Every row is the demo's setting (``cpu_tiny``, learning rate 5e-4) with the overrides it lists;
results go to ``DIR/results.json`` with tables and curves beside it (``experiments.study``).
"Text weights": the paper text's alpha_2 = 0.1 (L^GC) and alpha_3 = 0.5 (L^smooth), hrjax's
defaults when the collapse was reported, set explicitly by every row named without
"code_weights"; "code weights": the official code's alpha_2 = 0.5 and alpha_3 = 0.1, hrjax's
defaults since this study. The rows marked "before" reproduce the setting the collapse was
reported in (translations of the augmentation in absolute depth units, text weights).
"""

from __future__ import annotations

import sys

from experiments.study import Row, main
from hrjax.configs import ABSOLUTE_TRANSLATION, PAPER_TEXT_WEIGHTS

# Rows named without "code_weights" ran (and run) with the paper text's alpha_2 = 0.1 and
# alpha_3 = 0.5, hrjax's defaults when the collapse was reported: their descriptions say "text
# weights". The names are those of docs/results/stability*/results.json.
TEXT = PAPER_TEXT_WEIGHTS
BEFORE = (*ABSOLUTE_TRANSLATION, *TEXT)

ROWS = {row.name: row for row in [
    Row("absolute_units", BEFORE,
        "before: augmentation translations in absolute depth units (the official ranges), text weights"),
    Row("no_augment", ("augment.enabled=false", *TEXT), "augmentation off, text weights"),
    Row("relative_units", TEXT, "augmentation translations relative to the median depth, text weights"),
    Row("absolute_lr2e-4", (*BEFORE, "optim.learning_rate=2e-4"), "before, learning rate 2e-4"),
    Row("absolute_warmup", (*BEFORE, "optim.warmup_steps=500"), "before, linear warm-up over 500 steps"),
    Row("absolute_clip", (*BEFORE, "optim.clip_grad_norm=5"), "before, gradient norm clipped at 5"),
    Row("absolute_fixed_w", (*BEFORE, "loss.learn_augment_weights=false"),
        "before, w_t and w_q fixed at their initial values"),
    Row("absolute_bn_running", (*BEFORE, "augment.posenet_batchnorm=running"),
        "before, augmented pairs use the PoseNets' running BatchNorm statistics"),
    Row("absolute_alpha4_1", (*BEFORE, "loss.augment_weight=1.0"), "before, alpha_4 = 1 (official code)"),
    Row("absolute_start_half", (*BEFORE, "augment.start_fraction=0.5"), "before, augmentation from halfway"),
    Row("no_augment_lr2e-4", ("augment.enabled=false", "optim.learning_rate=2e-4", *TEXT),
        "augmentation off, text weights, learning rate 2e-4"),
    Row("no_augment_m1", ("augment.enabled=false", "model.num_pose_nets=1", *TEXT),
        "augmentation off, text weights, M = 1"),
    Row("no_augment_smooth_min", ("augment.enabled=false", "loss.smoothness_normalization=min", *TEXT),
        "augmentation off, text weights, min-normalised smoothness (paper text)"),
    Row("no_augment_no_geometry", ("augment.enabled=false", "loss.geometry_weight=0", "loss.smoothness_weight=0.5"),
        "augmentation off, alpha_2 = 0 (no L^GC), the text's alpha_3 = 0.5"),
    Row("relative_fixed_w", ("loss.learn_augment_weights=false", *TEXT),
        "relative units, text weights, w_t and w_q fixed"),
    Row("relative_bn_running", ("augment.posenet_batchnorm=running", *TEXT),
        "relative units, text weights, augmented pairs use the running BatchNorm statistics"),
    Row("relative_lr2e-4", ("optim.learning_rate=2e-4", *TEXT),
        "relative units, text weights, learning rate 2e-4"),
    Row("relative_alpha4_0.5", ("loss.augment_weight=0.5", *TEXT),
        "relative units, text weights, alpha_4 = 0.5"),
    Row("relative_code_weights", ("loss.geometry_weight=0.5", "loss.smoothness_weight=0.1"),
        "relative units, the code weights: alpha_2 = 0.5 (L^GC) and alpha_3 = 0.1 (L^smooth) as the "
        "official code computes (hrjax's defaults since this study)"),
    Row("relative_code_weights_lr2e-4", ("loss.geometry_weight=0.5", "loss.smoothness_weight=0.1",
                                         "optim.learning_rate=2e-4"),
        "relative units, the code weights, learning rate 2e-4"),
    Row("no_augment_code_weights", ("augment.enabled=false", "loss.geometry_weight=0.5", "loss.smoothness_weight=0.1"),
        "augmentation off, the official code's alpha_2 = 0.5 and alpha_3 = 0.1"),
    Row("absolute_code_weights", (*ABSOLUTE_TRANSLATION, "loss.geometry_weight=0.5", "loss.smoothness_weight=0.1"),
        "before (absolute units), with the official code's alpha_2 = 0.5 and alpha_3 = 0.1"),
    Row("relative_start_500", ("augment.start_step=500", *TEXT),
        "relative units, text weights, augmentation from step 500"),
    Row("relative_start_1000", ("augment.start_step=1000", *TEXT),
        "relative units, text weights, augmentation from step 1000"),
    Row("code_weights_fixed_w", ("loss.geometry_weight=0.5", "loss.smoothness_weight=0.1",
                                 "loss.learn_augment_weights=false"),
        "the code weights with w_t and w_q fixed at their initial values (no uncertainty weighting)"),
    Row("code_weights_bn_no_update", ("loss.geometry_weight=0.5", "loss.smoothness_weight=0.1",
                                      "augment.posenet_batchnorm=batch_no_update"),
        "the code weights; augmented pairs normalised by their own statistics but not updating the "
        "running ones that evaluation uses"),
    Row("code_weights_alpha4_1", ("loss.geometry_weight=0.5", "loss.smoothness_weight=0.1", "loss.augment_weight=1.0"),
        "the code weights with alpha_4 = 1 (official code)"),
    Row("code_weights_start_half", ("loss.geometry_weight=0.5", "loss.smoothness_weight=0.1",
                                    "augment.start_fraction=0.5"),
        "the code weights with augmentation from halfway (official code)"),
    Row("relative_fixed_w_bn_running", ("loss.learn_augment_weights=false", "augment.posenet_batchnorm=running", *TEXT),
        "relative units, text weights, w_t and w_q fixed, running BatchNorm statistics for the augmented pairs"),
]}

if __name__ == "__main__":
    sys.exit(main(
        sys.argv[1:], ROWS,
        description="Training stability of the demo setting, one factor at a time",
        base_config="cpu_tiny",
        base_overrides=["optim.learning_rate=5e-4"],  # the demo's rate; rows may override it
        default_steps=3000, default_seeds=(0, 1), default_out="docs/results/stability",
        compare=[("absolute_units", "relative_units"), ("relative_units", "relative_code_weights"),
                 ("no_augment", "no_augment_code_weights"), ("no_augment_code_weights", "relative_code_weights")],
    ))
