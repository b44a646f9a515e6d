"""The networks: ResNet18 encoder, DepthNet, PoseNet and HRModel (flax NNX, NHWC)."""

from hrjax.models.depth_net import DepthDecoder, DepthNet
from hrjax.models.layers import count_params, scaled_channels
from hrjax.models.model import HRModel, load_pretrained_encoders
from hrjax.models.pose_net import PoseDecoder, PoseNet
from hrjax.models.pretrained import convert_torchvision_resnet18, load_resnet18_npz, read_resnet18_npz
from hrjax.models.resnet import ResNet18Encoder

__all__ = [
    "DepthDecoder",
    "DepthNet",
    "HRModel",
    "PoseDecoder",
    "PoseNet",
    "ResNet18Encoder",
    "convert_torchvision_resnet18",
    "count_params",
    "load_pretrained_encoders",
    "load_resnet18_npz",
    "read_resnet18_npz",
    "scaled_channels",
]
