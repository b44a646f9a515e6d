"""The experiment config: typed sections of frozen dataclasses and their validation.

``Config`` has the sections ``model``, ``loss``, ``augment``, ``data``, ``optim`` and ``train``;
``validate`` checks value ranges and choices (``hrjax.choices``) and names the key at fault.
Reading configs from files, ``--set`` strings and JSON is ``hrjax.config.io``.
"""

from __future__ import annotations

import dataclasses

from hrjax.choices import CHOICES
from hrjax.errors import HrjaxError

RANDOM_INIT = "none"  # model.pretrained_encoder=none: random initialisation, on purpose


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    width: float = 1.0  # channel multiplier; 1.0 is ResNet18 / Monodepth2
    num_pose_nets: int = 2  # M
    # Initial homoscedastic weights of L_aug, translation and rotation (official PoseNetPWC2:
    # w_t = 0, w_r = -2.5).
    w_t_init: float = 0.0
    w_q_init: float = -3.0
    sync_batchnorm: bool = True  # BatchNorm statistics over the whole global batch
    # .npz from tools/convert_resnet18.py; "" = not set (random init, with a warning where
    # expects_pretrained), RANDOM_INIT = random init on purpose
    pretrained_encoder: str = ""
    expects_pretrained: bool = False  # the paper's configs: ImageNet-initialised encoders


@dataclasses.dataclass(frozen=True)
class LossConfig:
    photometric_weight: float = 1.0  # alpha_1
    # alpha_2 and alpha_3 as the official code computes them (geometry 0.5, smoothness 0.1). The
    # paper's text gives 0.1 and 0.5, the two swapped; with L^GC at 0.1 the weight mask
    # 1 - D^diff makes inconsistent depth pay wherever sigma > 0.1 and the DepthNet collapses
    # to flat maps at different scales (docs/results.md). hrjax.configs.PAPER_TEXT_WEIGHTS.
    geometry_weight: float = 0.5  # alpha_2
    smoothness_weight: float = 0.1  # alpha_3
    augment_weight: float = 2.0  # alpha_4 (official code: 1.0)
    l1_weight: float = 0.15  # lambda_rho; SSIM gets 1 - lambda_rho
    num_scales: int = 4
    stop_depth_coarse: bool = True  # stop_D on every depth at levels m < M
    compose_order: str = "consistent"  # "consistent": T_m @ T^r_m; "paper": T^r_m @ T_m
    smoothness_normalization: str = "max"  # "max" (official code) or "min" (paper text)
    auto_mask: bool = True
    weight_mask: bool = True  # M^weight = 1 - D^diff
    learn_augment_weights: bool = True  # w_t, w_q of L_aug learnt (paper); False: fixed at init
    # Distances of L_aug (hrjax.augment.loss.pose_distances). Translation: "norm" ||t - t_aug||
    # or "component_mean" (official augmentation_loss: the mean of sqrt(dt_i^2 + 1e-10) over
    # the three components). Rotation: "quaternion" (||q - q_aug||, unit quaternions with
    # w >= 0), "euler" (official default --augloss-mode euler: sqrt(|de|^2 + 1e-10) of the
    # Euler angles R = R_x R_y R_z) or "quat" (official --augloss-mode quat: the same of its
    # euler2quat of those angles, which reads them as yaw, pitch, roll).
    augment_translation_distance: str = "norm"
    augment_rotation_distance: str = "quaternion"
    # How L^R and L^GC are reduced; the defaults are design.md 2.2, the alternatives the official
    # code's (config official_code; docs/design.md section 3).
    auto_mask_error: str = "photometric"  # M^auto compares sigma; "l1": channel-mean |diff| only
    # The masked means divide by the "valid" pixels, or by those "valid_and_auto_mask" keeps.
    masked_mean_over: str = "valid"
    # > 0: a term is 0 unless its mask keeps more than this many elements, counted per channel
    # of the quantity (3 per pixel for L^R, 1 for L^GC) and over the batch when pooled
    # (official code: 10000).
    min_mask_elements: int = 0
    # "normalized": the losses see (x - 0.45) / 0.225, each channel's |diff| clipped to [0, 1].
    loss_images: str = "unit"
    # "pooled": one sum over the batch's examples divided by one count, not a mean per example
    # then over the batch. On N devices each shard pools its own examples (the mean over shards
    # is the global pooling only with equal counts) unless the objective is given the data axis
    # (objective.losses_from_predictions' axis_name).
    batch_reduction: str = "per_example"
    # How a coarse scale reaches full resolution: "bilinear_disparity" (Monodepth2: the disparity
    # upsampled bilinearly, then inverted) or "nearest_depth" (official code: inverted at its own
    # scale, then upsampled by nearest neighbour).
    depth_upsampling: str = "bilinear_disparity"


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    enabled: bool = True
    # Augmentation starts at the later of start_step and start_fraction * train.num_steps (the
    # official code switches it on halfway: start_fraction = 0.5).
    start_step: int = 0
    start_fraction: float = 0.0
    probability: float = 1.0  # per batch
    # Rotation about the camera axes (pitch = x, yaw = y, roll = z), degrees.
    rotation_sigma_deg: tuple[float, float, float] = (0.45, 2.25, 0.45)
    rotation_clip_deg: tuple[float, float, float] = (0.9, 4.5, 0.9)
    translation: bool = True  # the paper is 6-DoF; the official code defaults to rotation only
    # "relative": translation sigmas and clips are fractions of the median depth of the warped
    # frame (monocular depth has no fixed scale; these keep 86 % of a synthetic view's pixels
    # hit on average, docs/results.md); "absolute": in the network's depth units, as the
    # official code's (0.05, 0.025, 0.25) / (0.1, 0.075, 0.5): hrjax.configs.ABSOLUTE_TRANSLATION.
    translation_units: str = "relative"
    translation_sigma: tuple[float, float, float] = (0.01, 0.005, 0.05)
    translation_clip: tuple[float, float, float] = (0.02, 0.015, 0.1)
    dilation: int = 3  # kernel size of dilate(H'), odd
    # H2 = cv2.dilate(H', np.ones((4, 4)), 4) as img_aug2 (the 4 is cv2's dst argument, not the
    # iterations): a 4x4 window with cv2's anchor, two pixels up/left and one down/right;
    # replaces ``dilation``.
    dilation_4x4: bool = False
    # Official sharp(): disparity edges (Sobel magnitude of 50 disp / max > 3) refilled from
    # the nearest other pixel before the splat; exact within sharpen_radius columns.
    sharpen_depth: bool = False
    sharpen_radius: int = 16
    # Official collision mask: H' drops the hit pixels next to (not on) a pixel that several
    # points reached.
    collision_mask: bool = False
    # The pixels outside H2: "zero", or "gauss" (official --aug-padding default: clipped
    # standard normal noise mapped to [0, 1] as its uint8 image).
    padding: str = "zero"
    # Official compute_aug_pose / compute_aug_loss_inv: the chain also runs on (X^t_aug, X^t),
    # its intermediate warps through T_m @ T_aug with D^t, supervised with the inverse of
    # T_aug: "exact" (the SE(3) inverse) or "negated" (official: the pose of the negated
    # 6-vector, -t and -Euler angles).
    inverse_chain: bool = False
    inverse_label: str = "exact"
    inpaint_radius: int = 3
    filler: str = "telea"  # "telea" (OpenCV, host) or "diffuse" (pure JAX)
    # BatchNorm of the PoseNets on the augmented pairs: "batch" (their own batch statistics, and
    # the running statistics updated with them), "running" (the running statistics of the
    # real pairs, not updated by the augmented ones) or "batch_no_update" (their own batch
    # statistics, but the running statistics that evaluation uses come from the real pairs only).
    posenet_batchnorm: str = "batch"


@dataclasses.dataclass(frozen=True)
class DataConfig:
    dataset: str = "synthetic"  # synthetic | kitti_raw | kitti_odom | folder
    root: str = ""  # dataset root; for "synthetic" where it is rendered ("" = <workdir>/synthetic)
    split_file: str = ""  # kitti_raw: lines "folder frame side"
    sequences: tuple[str, ...] = ()  # kitti_odom / synthetic: sequence names ("" = all)
    intrinsics_file: str = ""  # folder: calib.txt, 3x3 matrix or normalised intrinsics
    height: int = 256
    width: int = 832
    flip: bool = True
    num_threads: int = 2
    synthetic_sequences: int = 2
    synthetic_frames: int = 100
    synthetic_seed: int = 0
    # Held-out evaluation (train.eval_every; hrjax.eval.heldout): the synthetic world renders a
    # test drive of another world seed; kitti_odom uses eval_sequence (poses); kitti_raw the
    # frames of eval_split_file with eval_gt_depths (gt_depths.npz in split order).
    eval_frames: int = 60  # at most this many frames (the synthetic test drive's length)
    eval_sequence: str = ""
    eval_split_file: str = ""
    eval_gt_depths: str = ""
    # Training skips an unreadable frame (a warning naming it, data/skipped in metrics.jsonl)
    # and stops when more than this many distinct examples could not be read.
    max_skipped: int = 10


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    learning_rate: float = 1e-4
    b1: float = 0.9
    b2: float = 0.999
    decay_steps: int = 0  # step decay every this many steps; 0 = constant rate
    decay_factor: float = 0.1
    warmup_steps: int = 0  # linear warm-up from 0 over this many updates; 0 = none
    # The rate over the elapsed fraction p of the run's budget (the larger of updates applied /
    # train.num_steps and, under a time budget, training seconds / max_seconds): "constant";
    # "cosine" lr * (f + (1 - f) (1 + cos(pi p)) / 2); "linear" lr * (1 - (1 - f) p), where
    # f = final_fraction is the rate at the end of the budget as a fraction of learning_rate.
    # decay_start = s holds the full rate until p = s and runs the schedule over the rest, on
    # (p - s) / (1 - s): a constant rate that anneals over the last 1 - s of the budget.
    schedule: str = "constant"
    final_fraction: float = 0.0
    decay_start: float = 0.0
    clip_grad_norm: float = 0.0  # clip the global gradient norm to this; 0 = no clipping


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 4  # global batch, split over devices
    num_steps: int = 200_000
    log_every: int = 10
    eval_every: int = 0  # held-out evaluation every this many steps (0 = never), see DataConfig
    checkpoint_every: int = 1000
    # Asynchronous saves write while the next steps run; a kill during one goes back to the
    # checkpoint before it (up to checkpoint_every + one save's steps lost). False: each save
    # finishes before the next step (at most checkpoint_every lost), at a save's time each.
    async_checkpoints: bool = True
    keep_checkpoints: int = 3
    seed: int = 0
    # A step with a non-finite loss or gradient changes nothing (train/skipped_steps counts
    # them); this many in a row stop the run (the learning rate or the data is the likely cause).
    max_nonfinite_in_a_row: int = 20


@dataclasses.dataclass(frozen=True)
class Config:
    name: str = "default"
    description: str = ""
    model: ModelConfig = ModelConfig()
    loss: LossConfig = LossConfig()
    augment: AugmentConfig = AugmentConfig()
    data: DataConfig = DataConfig()
    optim: OptimConfig = OptimConfig()
    train: TrainConfig = TrainConfig()

    def replace(self, **sections) -> "Config":
        """A copy with whole sections or top-level fields replaced, then validated."""
        return validate(dataclasses.replace(self, **sections))


def validate(config: Config) -> Config:
    """Checks value ranges and choices; raises HrjaxError naming the key."""

    def fail(key: str, message: str):
        raise HrjaxError(f"config {config.name!r}: {key} {message}")

    for key, choices in CHOICES.items():
        value = get_value(config, key)
        if value not in choices:
            fail(key, f"is {value!r}, expected one of {', '.join(choices)}")
    for key in ("data.height", "data.width"):
        value = get_value(config, key)
        if value <= 0 or value % 32:
            fail(key, f"is {value}; image sizes must be positive multiples of 32 (ResNet strides)")
    if not 1 <= config.model.num_pose_nets <= 4:
        fail("model.num_pose_nets", f"is {config.model.num_pose_nets}; 1..4 PoseNets are supported")
    if config.model.width <= 0:
        fail("model.width", "must be positive")
    if not 1 <= config.loss.num_scales <= 4:
        fail("loss.num_scales", "must be 1..4")
    for key in ("loss.l1_weight", "augment.probability", "augment.start_fraction"):
        if not 0.0 <= get_value(config, key) <= 1.0:
            fail(key, "must lie in [0, 1]")
    if config.loss.min_mask_elements < 0:
        fail("loss.min_mask_elements", "must be non-negative (0 = no threshold)")
    if config.train.eval_every < 0:
        fail("train.eval_every", "must be non-negative (0 = no held-out evaluation)")
    if config.data.max_skipped < 0:
        fail("data.max_skipped", "must be non-negative (0 = stop at the first unreadable frame)")
    if config.train.max_nonfinite_in_a_row < 1:
        fail("train.max_nonfinite_in_a_row", "must be at least 1")
    if config.data.eval_frames < 6:
        fail("data.eval_frames", "must be at least 6 (the 5-frame snippet ATE)")
    if config.augment.dilation < 1 or config.augment.dilation % 2 == 0:
        fail("augment.dilation", "must be a positive odd kernel size")
    if config.augment.sharpen_radius < 0:
        fail("augment.sharpen_radius", "must be non-negative")
    for key in ("rotation_sigma_deg", "rotation_clip_deg", "translation_sigma", "translation_clip"):
        value = getattr(config.augment, key)
        if len(value) != 3 or any(v < 0 for v in value):
            fail(f"augment.{key}", "must be three non-negative numbers")
    if config.train.batch_size < 1:
        fail("train.batch_size", "must be at least 1")
    if config.train.num_steps < 0:
        fail("train.num_steps", "must be non-negative")
    for key in ("log_every", "checkpoint_every", "keep_checkpoints"):
        if getattr(config.train, key) < 1:
            fail(f"train.{key}", "must be at least 1")
    if config.optim.learning_rate <= 0:
        fail("optim.learning_rate", "must be positive")
    if config.optim.warmup_steps < 0:
        fail("optim.warmup_steps", "must be non-negative")
    if not 0.0 <= config.optim.final_fraction <= 1.0:
        fail("optim.final_fraction", "must lie in [0, 1]")
    if not 0.0 <= config.optim.decay_start < 1.0:
        fail("optim.decay_start", "must lie in [0, 1)")
    if config.optim.decay_steps > 0 and config.optim.schedule != "constant":
        fail("optim.decay_steps", f"is {config.optim.decay_steps} with optim.schedule "
             f"{config.optim.schedule!r}: the step decay and a budget schedule do not combine "
             "(set optim.decay_steps=0 or optim.schedule=constant)")
    if config.optim.clip_grad_norm < 0:
        fail("optim.clip_grad_norm", "must be non-negative (0 = no clipping)")
    return config


def get_value(config: Config, key: str):
    obj = config
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


def section_replace(config: Config, **changes) -> Config:
    """``section_replace(cfg, loss=dict(geometry_weight=0.2))``: field-level edits of sections."""
    updated = {
        name: dataclasses.replace(getattr(config, name), **fields) for name, fields in changes.items()
    }
    return validate(dataclasses.replace(config, **updated))
