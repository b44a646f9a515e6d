"""Table III(b) as the official PyTorch code runs it where it differs from the paper's text.

alpha_4 = 1.0, augmentation rotation-only and switched on halfway through training (the code's
--aug-prob 2: from halfway, every batch); alpha_2 = 0.5 and alpha_3 = 0.1 (train.py's -c 0.5 -s
0.1, also hrjax's defaults); the smoothness normalisation is the code's max-normalisation (also
hrjax's default). L^R and L^GC are reduced as loss_functions.py does: the auto-mask compares the
plain L1 difference, the masked means divide by the pixels that are valid and kept by the
auto-mask, pooled over the batch, a term whose mask keeps 10000 elements or fewer is 0, and the
losses (smoothness included) see the normalised images (x - 0.45) / 0.225 with each channel's
|difference| clipped to [0, 1].
"""

import dataclasses

from hrjax.configs import paper_table3b_augmentation


def get_config():
    config = paper_table3b_augmentation.get_config()
    return config.replace(
        name="official_code",
        description=__doc__.splitlines()[0],
        loss=dataclasses.replace(
            config.loss,
            augment_weight=1.0,
            geometry_weight=0.5,
            smoothness_weight=0.1,
            smoothness_normalization="max",
            auto_mask_error="l1",
            masked_mean_over="valid_and_auto_mask",
            min_mask_elements=10000,
            loss_images="normalized",
            batch_reduction="pooled",
            depth_upsampling="nearest_depth",
        ),
        augment=dataclasses.replace(
            config.augment, translation=False, start_fraction=0.5
        ),
    )
