"""The test suite's run: the smallest networks, image, scales and world that still take every
code path of the full method (M = 2, stop_D, 6-DoF augmentation, two scales, a held-out drive)."""

from hrjax.config import AugmentConfig, Config, DataConfig, LossConfig, ModelConfig, OptimConfig, TrainConfig


def get_config():
    return Config(
        name="cpu_test",
        description=__doc__.splitlines()[0],
        # 1/16 width: 4..32 channels; 32x64 leaves the deepest encoder level 1x2 pixels.
        model=ModelConfig(width=0.0625, num_pose_nets=2),
        # Two scales take the coarse-scale upsampling path at half the compile of four.
        loss=LossConfig(num_scales=2),
        augment=AugmentConfig(enabled=True),
        data=DataConfig(dataset="synthetic", height=32, width=64, synthetic_sequences=1,
                        synthetic_frames=6, eval_frames=6),
        # The demo's rate: `hrjax demo` and `hrjax train` of this config compile one program.
        optim=OptimConfig(learning_rate=5e-4),
        # Batch 4: it splits over the multi-host test's 2 x 2 devices, and the one-device runs
        # that test compares with are the programs every other trainer of the suite loads.
        train=TrainConfig(batch_size=4, num_steps=2, log_every=1, checkpoint_every=2),
    )
