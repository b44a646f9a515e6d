"""Typed, validated experiment configurations: the schema (``schema.py``) and its I/O (``io.py``).

An experiment is a Python file with ``get_config() -> Config`` (big_vision style); the shipped
ones are in ``hrjax/configs/`` and load by name: ``load_config("paper_table3b_augmentation",
["loss.geometry_weight=0.2"])``.
"""

from hrjax.choices import (
    COMPOSE_ORDERS,
    DATASETS,
    FILLERS,
    PADDINGS,
    ROTATION_DISTANCES,
    SMOOTHNESS_NORMALIZATIONS,
    TRANSLATION_DISTANCES,
)
from hrjax.config.io import (
    CONFIG_DIR,
    apply_overrides,
    available_configs,
    dumps,
    from_dict,
    load_config,
    to_dict,
)
from hrjax.config.schema import (
    RANDOM_INIT,
    AugmentConfig,
    Config,
    DataConfig,
    LossConfig,
    ModelConfig,
    OptimConfig,
    TrainConfig,
    get_value,
    section_replace,
    validate,
)

# Names that moved out of hrjax.config, importable from here for one release. Resolved on first
# use (PEP 562): their new modules import this one, and some import JAX.
_MOVED = {
    "augment_start_step": "hrjax.augment.term",
    "pretrained_warning": "hrjax.model_factory",
    "PAPER_TEXT_WEIGHTS": "hrjax.configs",
    "ABSOLUTE_TRANSLATION": "hrjax.configs",
    "OFFICIAL_README_AUGMENTATION": "hrjax.configs",
    "OFFICIAL_DEFAULT_SCHEDULE": "hrjax.configs",
}


def __getattr__(name: str):
    if name in _MOVED:
        import importlib

        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module 'hrjax.config' has no attribute {name!r}")


__all__ = [
    "AugmentConfig",
    "CONFIG_DIR",
    "COMPOSE_ORDERS",
    "Config",
    "DATASETS",
    "DataConfig",
    "FILLERS",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "PADDINGS",
    "RANDOM_INIT",
    "ROTATION_DISTANCES",
    "SMOOTHNESS_NORMALIZATIONS",
    "TRANSLATION_DISTANCES",
    "TrainConfig",
    "apply_overrides",
    "available_configs",
    "dumps",
    "from_dict",
    "get_value",
    "load_config",
    "section_replace",
    "to_dict",
    "validate",
]
