"""The HRModel a config describes: its construction and its pretrained encoder weights."""

from __future__ import annotations

import dataclasses

from flax import nnx

from hrjax.config import RANDOM_INIT, Config, ModelConfig
from hrjax.models import HRModel, load_pretrained_encoders

# The mesh axis the train step averages over (gradients, metrics, BatchNorm statistics).
DATA_AXIS = "data"


def pretrained_path(model_config: ModelConfig) -> str:
    """The encoder weights to load: ``model.pretrained_encoder``, "" for random initialisation."""
    path = model_config.pretrained_encoder
    return "" if path.strip().lower() == RANDOM_INIT else path


def without_pretrained(model_config: ModelConfig) -> ModelConfig:
    """The same model without encoder weights to read (for shapes, or weights read afterwards)."""
    return dataclasses.replace(model_config, pretrained_encoder=RANDOM_INIT)


def build_model(model_config: ModelConfig, *, seed: int = 0, axis_name: str | None = DATA_AXIS):
    """An HRModel from the config; BatchNorm statistics synchronise over ``axis_name`` when
    ``model_config.sync_batchnorm`` (the train step always runs with that axis bound)."""
    model = HRModel(
        model_config.num_pose_nets,
        width=model_config.width,
        w_t_init=model_config.w_t_init,
        w_q_init=model_config.w_q_init,
        bn_axis_name=axis_name if model_config.sync_batchnorm else None,
        rngs=nnx.Rngs(seed),
    )
    if pretrained_path(model_config):
        load_pretrained_encoders(model, model_config.pretrained_encoder)
    return model


def pretrained_warning(config: Config) -> str | None:
    """One line when a config meant for ImageNet-initialised encoders has none, else None."""
    if not config.model.expects_pretrained or config.model.pretrained_encoder:
        return None
    return (f"config {config.name!r} expects ImageNet-initialised encoders (the paper's setting), but "
            "model.pretrained_encoder is empty: training from RANDOM weights. Convert torchvision's "
            "resnet18 with tools/convert_resnet18.py and pass --set model.pretrained_encoder=resnet18.npz, "
            f"or --set model.pretrained_encoder={RANDOM_INIT} to train from random weights on purpose")
