"""Typed, validated experiment configurations.

An experiment is a Python file with ``get_config() -> Config`` (big_vision style). The shipped
ones live in ``hrjax/configs/`` (``configs/`` at the repository root points there) and can be
named without a path: ``load_config("paper_table3b_augmentation")``. Values are overridden with
``key=value`` strings (``--set loss.geometry_weight=0.2``), parsed by the field's type.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import typing
from collections.abc import Iterable
from pathlib import Path

from hrjax.errors import HrjaxError

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    width: float = 1.0  # channel multiplier; 1.0 is ResNet18 / Monodepth2
    num_pose_nets: int = 2  # M
    # Initial homoscedastic weights of L_aug, translation and rotation (official PoseNetPWC2:
    # w_t = 0, w_r = -2.5).
    w_t_init: float = 0.0
    w_q_init: float = -3.0
    sync_batchnorm: bool = True  # BatchNorm statistics over the whole global batch
    # .npz from tools/convert_resnet18.py; "" = random init, "none" = random init on purpose
    # (no warning where expects_pretrained)
    pretrained_encoder: str = ""
    expects_pretrained: bool = False  # the paper's configs: ImageNet-initialised encoders


@dataclasses.dataclass(frozen=True)
class LossConfig:
    photometric_weight: float = 1.0  # alpha_1
    # alpha_2 and alpha_3 as the official code computes them (geometry 0.5, smoothness 0.1). The
    # paper's text gives 0.1 and 0.5, the two swapped; with L^GC at 0.1 the weight mask
    # 1 - D^diff makes inconsistent depth pay wherever sigma > 0.1 and the DepthNet collapses
    # to flat maps at different scales (docs/results.md). PAPER_TEXT_WEIGHTS below.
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
    # official code's (0.05, 0.025, 0.25) / (0.1, 0.075, 0.5): ABSOLUTE_TRANSLATION below.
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


# The paper's text's alpha_2 (L^GC) and alpha_3 (L^smooth), swapped against its official code.
PAPER_TEXT_WEIGHTS = ("loss.geometry_weight=0.1", "loss.smoothness_weight=0.5")

# The official code's translation ranges, in its absolute depth units (--set strings).
ABSOLUTE_TRANSLATION = (
    "augment.translation_units=absolute",
    "augment.translation_sigma=0.05,0.025,0.25",
    "augment.translation_clip=0.1,0.075,0.5",
)


# The official README's depth-training command where it departs from train.py's defaults
# (config official_code follows the defaults): --aug-padding zero --augloss-mode quat.
OFFICIAL_README_AUGMENTATION = ("augment.padding=zero", "loss.augment_rotation_distance=quat")

# train.py's default schedule, --aug-prob 0.5: a coin per batch from the first step (config
# official_code follows the README's --aug-prob 2.0: every batch from halfway).
OFFICIAL_DEFAULT_SCHEDULE = ("augment.start_fraction=0", "augment.probability=0.5")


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
    clip_grad_norm: float = 0.0  # clip the global gradient norm to this; 0 = no clipping


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 4  # global batch, split over devices
    num_steps: int = 200_000
    log_every: int = 10
    eval_every: int = 0  # held-out evaluation every this many steps (0 = never), see DataConfig
    checkpoint_every: int = 1000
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


# The choices of the string options, here once; the modules that act on them import them.
COMPOSE_ORDERS = ("consistent", "paper")
SMOOTHNESS_NORMALIZATIONS = ("max", "min")
FILLERS = ("telea", "diffuse")
PADDINGS = ("zero", "gauss")
TRANSLATION_DISTANCES = ("norm", "component_mean")
ROTATION_DISTANCES = ("quaternion", "euler", "quat")
DATASETS = ("kitti_raw", "kitti_odom", "folder", "synthetic")

_CHOICES = {
    "loss.compose_order": COMPOSE_ORDERS,
    "loss.smoothness_normalization": SMOOTHNESS_NORMALIZATIONS,
    "loss.auto_mask_error": ("photometric", "l1"),
    "loss.masked_mean_over": ("valid", "valid_and_auto_mask"),
    "loss.loss_images": ("unit", "normalized"),
    "loss.batch_reduction": ("per_example", "pooled"),
    "loss.depth_upsampling": ("bilinear_disparity", "nearest_depth"),
    "augment.filler": FILLERS,
    "augment.padding": PADDINGS,
    "augment.inverse_label": ("exact", "negated"),
    "loss.augment_translation_distance": TRANSLATION_DISTANCES,
    "loss.augment_rotation_distance": ROTATION_DISTANCES,
    "augment.translation_units": ("relative", "absolute"),
    "augment.posenet_batchnorm": ("batch", "running", "batch_no_update"),
    "data.dataset": DATASETS,
}


def validate(config: Config) -> Config:
    """Checks value ranges and choices; raises HrjaxError naming the key."""

    def fail(key: str, message: str):
        raise HrjaxError(f"config {config.name!r}: {key} {message}")

    for key, choices in _CHOICES.items():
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
    if not 0.0 <= config.loss.l1_weight <= 1.0:
        fail("loss.l1_weight", "must lie in [0, 1]")
    if config.loss.min_mask_elements < 0:
        fail("loss.min_mask_elements", "must be non-negative (0 = no threshold)")
    if not 0.0 <= config.augment.probability <= 1.0:
        fail("augment.probability", "must lie in [0, 1]")
    if not 0.0 <= config.augment.start_fraction <= 1.0:
        fail("augment.start_fraction", "must lie in [0, 1]")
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
    if config.optim.clip_grad_norm < 0:
        fail("optim.clip_grad_norm", "must be non-negative (0 = no clipping)")
    return config


def get_value(config: Config, key: str):
    obj = config
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


def _field_types(cls) -> dict[str, typing.Any]:
    return typing.get_type_hints(cls)


def _parse(text: str, annotation, key: str):
    """Parses a command-line string into the type of a config field."""
    origin = typing.get_origin(annotation)
    try:
        if annotation is bool:
            lowered = text.strip().lower()
            if lowered in ("1", "true", "yes", "on"):
                return True
            if lowered in ("0", "false", "no", "off"):
                return False
            raise ValueError(text)
        if annotation is int:
            return int(text)
        if annotation is float:
            return float(text)
        if annotation is str:
            return text
        if origin is tuple:
            args = typing.get_args(annotation)
            stripped = text.strip().strip("()[]")
            items = [item.strip() for item in stripped.split(",") if item.strip()]
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(_parse(item, args[0], key) for item in items)
            if len(items) != len(args):
                raise ValueError(f"expected {len(args)} comma-separated values")
            return tuple(_parse(item, arg, key) for item, arg in zip(items, args))
    except ValueError as err:
        raise HrjaxError(f"--set {key}={text}: cannot read as {_type_name(annotation)} ({err})") from None
    raise HrjaxError(f"--set {key}: unsupported field type {annotation}")


def _type_name(annotation) -> str:
    return getattr(annotation, "__name__", str(annotation))


def apply_overrides(config: Config, overrides: Iterable[str]) -> Config:
    """Applies ``section.field=value`` strings; an unknown key is an error."""
    for item in overrides:
        if "=" not in item:
            raise HrjaxError(f"--set {item!r}: expected key=value, e.g. loss.geometry_weight=0.2")
        key, text = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        sections = _field_types(Config)
        if len(parts) == 1 and parts[0] in ("name", "description"):
            config = dataclasses.replace(config, **{parts[0]: text})
            continue
        if len(parts) != 2 or parts[0] not in sections or not dataclasses.is_dataclass(sections[parts[0]]):
            raise HrjaxError(f"--set {key}: unknown config key (sections: {', '.join(_section_names())})")
        section_name, field_name = parts
        section = getattr(config, section_name)
        fields = _field_types(type(section))
        if field_name not in fields:
            raise HrjaxError(
                f"--set {key}: unknown config key; {section_name} has {', '.join(sorted(fields))}"
            )
        value = _parse(text, fields[field_name], key)
        config = dataclasses.replace(
            config, **{section_name: dataclasses.replace(section, **{field_name: value})}
        )
    return validate(config)


def _section_names() -> list[str]:
    return [name for name, t in _field_types(Config).items() if dataclasses.is_dataclass(t)]


def available_configs() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.py") if not p.name.startswith("_"))


def _resolve(name_or_path: str) -> Path:
    path = Path(name_or_path)
    if path.suffix == ".py" or len(path.parts) > 1:
        if not path.exists():
            raise HrjaxError(f"config file {path} does not exist")
        return path
    shipped = CONFIG_DIR / f"{name_or_path}.py"
    if not shipped.exists():
        raise HrjaxError(
            f"unknown config {name_or_path!r}; shipped configs: {', '.join(available_configs())}"
        )
    return shipped


def load_config(name_or_path: str, overrides: Iterable[str] = ()) -> Config:
    """Loads ``get_config()`` from a config file (or a shipped config by name) and applies overrides."""
    path = _resolve(name_or_path)
    spec = importlib.util.spec_from_file_location(f"hrjax_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except Exception as err:  # a user's config file: report where it broke
        raise HrjaxError(f"config file {path}: {type(err).__name__}: {err}") from err
    if not hasattr(module, "get_config"):
        raise HrjaxError(f"config file {path} defines no get_config()")
    try:
        config = module.get_config()
    except HrjaxError:
        raise
    except Exception as err:  # a user's get_config(): report where it broke
        raise HrjaxError(f"config file {path}: get_config() raised {type(err).__name__}: {err}") from err
    if not isinstance(config, Config):
        raise HrjaxError(f"config file {path}: get_config() returned {type(config).__name__}, not Config")
    return apply_overrides(validate(config), overrides)


def to_dict(config: Config) -> dict:
    return dataclasses.asdict(config)


def from_dict(data: dict) -> Config:
    """Inverse of ``to_dict`` (e.g. the config.json of a work directory); unknown keys are errors."""
    sections = {}
    hints = _field_types(Config)
    for key, value in data.items():
        if key not in hints:
            raise HrjaxError(f"config: unknown key {key!r}")
        cls = hints[key]
        if dataclasses.is_dataclass(cls):
            fields = _field_types(cls)
            unknown = set(value) - set(fields)
            if unknown:
                raise HrjaxError(f"config: unknown keys in {key}: {', '.join(sorted(unknown))}")
            sections[key] = cls(
                **{k: tuple(v) if typing.get_origin(fields[k]) is tuple else v for k, v in value.items()}
            )
        else:
            sections[key] = value
    return validate(Config(**sections))


def dumps(config: Config) -> str:
    return json.dumps(to_dict(config), indent=2, sort_keys=True)


RANDOM_INIT = "none"  # model.pretrained_encoder=none: random initialisation, on purpose


def pretrained_warning(config: Config) -> str | None:
    """One line when a config meant for ImageNet-initialised encoders has none, else None."""
    if not config.model.expects_pretrained or config.model.pretrained_encoder:
        return None
    return (f"config {config.name!r} expects ImageNet-initialised encoders (the paper's setting), but "
            "model.pretrained_encoder is empty: training from RANDOM weights. Convert torchvision's "
            "resnet18 with tools/convert_resnet18.py and pass --set model.pretrained_encoder=resnet18.npz, "
            f"or --set model.pretrained_encoder={RANDOM_INIT} to train from random weights on purpose")


def augment_start_step(config: Config) -> int:
    """The first step with augmentation: the later of ``augment.start_step`` and
    ``augment.start_fraction * train.num_steps`` (rounded up)."""
    import math

    fraction_step = math.ceil(config.augment.start_fraction * config.train.num_steps)
    return max(int(config.augment.start_step), int(fraction_step))


def section_replace(config: Config, **changes) -> Config:
    """``section_replace(cfg, loss=dict(geometry_weight=0.2))``: field-level edits of sections."""
    updated = {
        name: dataclasses.replace(getattr(config, name), **fields) for name, fields in changes.items()
    }
    return validate(dataclasses.replace(config, **updated))


__all__ = [
    "AugmentConfig",
    "Config",
    "DataConfig",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "TrainConfig",
    "apply_overrides",
    "augment_start_step",
    "pretrained_warning",
    "available_configs",
    "dumps",
    "from_dict",
    "load_config",
    "section_replace",
    "to_dict",
    "validate",
]
