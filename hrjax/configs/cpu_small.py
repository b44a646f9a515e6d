"""A CPU-sized run of the paper's method: full networks, 128x416, the synthetic world."""

from hrjax.config import AugmentConfig, Config, DataConfig, ModelConfig, TrainConfig


def get_config():
    return Config(
        name="cpu_small",
        description=__doc__,
        model=ModelConfig(num_pose_nets=2),
        augment=AugmentConfig(enabled=True),
        data=DataConfig(dataset="synthetic", height=128, width=416, synthetic_sequences=4,
                        synthetic_frames=100),
        train=TrainConfig(batch_size=4, num_steps=5000, log_every=10, checkpoint_every=500),
    )
