"""Table III(b) as the official PyTorch code runs it where it differs from the paper's text.

alpha_4 = 1.0, augmentation rotation-only and switched on halfway through training (the code's
--aug-prob 2: from halfway, every batch); alpha_2 = 0.5 and alpha_3 = 0.1 (train.py's -c 0.5 -s
0.1, also hrjax's defaults); the smoothness normalisation is the code's max-normalisation (also
hrjax's default). L^R and L^GC are reduced as loss_functions.py does: the auto-mask compares the
plain L1 difference, the masked means divide by the pixels that are valid and kept by the
auto-mask, pooled over the batch, a term whose mask keeps 10000 elements or fewer is 0, and the
losses (smoothness included) see the normalised images (x - 0.45) / 0.225 with each channel's
|difference| clipped to [0, 1].

The augmentation follows img_aug2, augmentation_loss and PoseNetPWC2 at train.py's defaults:
the depth sharpened before the splat, the collision mask, H2 a 4x4 dilation, Gaussian padding
(--aug-padding gauss), the inverse chain supervised with the negated pose, per-component
translation and Euler-angle distances (--augloss-mode euler), w_t = 0 and w_r = -2.5. (The
README's depth command instead passes --aug-padding zero --augloss-mode quat:
``hrjax.configs.OFFICIAL_README_AUGMENTATION``; its --aug-prob 2.0 is the schedule above,
train.py's default --aug-prob 0.5 is ``hrjax.configs.OFFICIAL_DEFAULT_SCHEDULE``.)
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
            augment_translation_distance="component_mean",
            augment_rotation_distance="euler",
        ),
        augment=dataclasses.replace(
            config.augment,
            translation=False,
            start_fraction=0.5,
            sharpen_depth=True,
            collision_mask=True,
            dilation_4x4=True,
            padding="gauss",
            inverse_chain=True,
            inverse_label="negated",
        ),
        model=dataclasses.replace(config.model, w_t_init=0.0, w_q_init=-2.5),
    )
