"""The shipped experiments (one file per config, ``get_config()``) and the presets: ``--set``
strings that studies and tests apply to them (``load_config(name, PRESET)``)."""

# The paper's text's alpha_2 (L^GC) and alpha_3 (L^smooth), swapped against its official code.
PAPER_TEXT_WEIGHTS = ("loss.geometry_weight=0.1", "loss.smoothness_weight=0.5")

# The official code's translation ranges, in its absolute depth units (--set strings).
ABSOLUTE_TRANSLATION = (
    "augment.translation_units=absolute",
    "augment.translation_sigma=0.05,0.025,0.25",
    "augment.translation_clip=0.1,0.075,0.5",
)

# The official README's depth-training command where it departs from train.py's defaults
# (config official_code follows the defaults): --aug-padding zero --augloss-mode quat.
OFFICIAL_README_AUGMENTATION = ("augment.padding=zero", "loss.augment_rotation_distance=quat")

# train.py's default schedule, --aug-prob 0.5: a coin per batch from the first step (config
# official_code follows the README's --aug-prob 2.0: every batch from halfway).
OFFICIAL_DEFAULT_SCHEDULE = ("augment.start_fraction=0", "augment.probability=0.5")
