"""The demo's default (hrjax demo): cpu_tiny without the pose augmentation, the best row measured.

At this scale no augmented row beat M = 2 with stop_D (the `stop_depth` row) on the 5-frame ATE,
paired over five seeds (docs/results.md, section 4); `--set augment.enabled=true` trains the
paper's full method, cpu_tiny."""

import dataclasses

from hrjax.configs.cpu_tiny import get_config as cpu_tiny


def get_config():
    tiny = cpu_tiny()
    return dataclasses.replace(tiny, name="cpu_demo", description=__doc__.splitlines()[0],
                               augment=dataclasses.replace(tiny.augment, enabled=False))
