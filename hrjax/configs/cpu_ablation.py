"""The CPU scale of the Table III study (experiments/ablation.py): quarter-width networks at 64x192
on the synthetic world, 1000 steps, sized so that the whole table runs in an afternoon on 2 cores
(docs/results.md, section 3, has the times and why not 32x96)."""

from hrjax.config import AugmentConfig, Config, DataConfig, ModelConfig, OptimConfig, TrainConfig


def get_config():
    return Config(
        name="cpu_ablation",
        description=__doc__.splitlines()[0],
        model=ModelConfig(width=0.25, num_pose_nets=2),
        augment=AugmentConfig(enabled=True),
        data=DataConfig(dataset="synthetic", height=64, width=192, synthetic_sequences=4,
                        synthetic_frames=60),
        # `--set optim.schedule=cosine` anneals the rate over train.num_steps (experiments/lr_schedule.py).
        optim=OptimConfig(learning_rate=5e-4, schedule="constant"),
        train=TrainConfig(batch_size=4, num_steps=1000, log_every=10, checkpoint_every=250),
    )
