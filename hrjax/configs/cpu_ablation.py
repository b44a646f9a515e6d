"""The CPU scale of the Table III study (benchmarks/ablation.py): quarter-width networks at 64x192
on the synthetic world, 1000 steps, so that the 31 runs of the whole table take about three hours on
2 cores. At 32x96 the encoder's last feature map is 1x3 and the single-PoseNet row's depth
saturated at the disparity bound within 100 steps (docs/results.md, section 3)."""

from hrjax.config import AugmentConfig, Config, DataConfig, ModelConfig, OptimConfig, TrainConfig


def get_config():
    return Config(
        name="cpu_ablation",
        description=__doc__.splitlines()[0],
        model=ModelConfig(width=0.25, num_pose_nets=2),
        augment=AugmentConfig(enabled=True),
        data=DataConfig(dataset="synthetic", height=64, width=192, synthetic_sequences=4,
                        synthetic_frames=60),
        optim=OptimConfig(learning_rate=5e-4),
        train=TrainConfig(batch_size=4, num_steps=1000, log_every=10, checkpoint_every=250),
    )
