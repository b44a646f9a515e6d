"""A minutes-long CPU run of the full method: quarter-width networks at 64x192, synthetic world.

The studies and tests train it; `hrjax demo` trains cpu_demo, the same without augmentation."""

from hrjax.config import AugmentConfig, Config, DataConfig, ModelConfig, OptimConfig, TrainConfig


def get_config():
    return Config(
        name="cpu_tiny",
        description=__doc__,
        model=ModelConfig(width=0.25, num_pose_nets=2),
        augment=AugmentConfig(enabled=True),
        data=DataConfig(dataset="synthetic", height=64, width=192, synthetic_sequences=4,
                        synthetic_frames=60),
        # The demo's rate is hrjax demo's DEMO_OVERRIDES. `--set optim.schedule=cosine` anneals it
        # over the run's budget (--steps or --minutes); experiments/lr_schedule.py compares the two.
        optim=OptimConfig(schedule="constant"),
        train=TrainConfig(batch_size=4, num_steps=2000, log_every=10, checkpoint_every=200),
    )
