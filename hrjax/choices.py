"""The choices of the configs' string options, here once: ``hrjax.config`` validates a config
against them and the modules that act on an option check their arguments with them."""

COMPOSE_ORDERS = ("consistent", "paper")
SMOOTHNESS_NORMALIZATIONS = ("max", "min")
AUTO_MASK_ERRORS = ("photometric", "l1")
MASKED_MEAN_OVER = ("valid", "valid_and_auto_mask")
LOSS_IMAGES = ("unit", "normalized")
BATCH_REDUCTIONS = ("per_example", "pooled")
DEPTH_UPSAMPLINGS = ("bilinear_disparity", "nearest_depth")
TRANSLATION_DISTANCES = ("norm", "component_mean")
ROTATION_DISTANCES = ("quaternion", "euler", "quat")
FILLERS = ("telea", "diffuse")
PADDINGS = ("zero", "gauss")
INVERSE_LABELS = ("exact", "negated")
TRANSLATION_UNITS = ("relative", "absolute")
POSENET_BATCHNORMS = ("batch", "running", "batch_no_update")
DATASETS = ("kitti_raw", "kitti_odom", "folder", "synthetic")
# optim.schedule: the rate over the elapsed fraction of the run's budget (hrjax.train.state)
LR_SCHEDULES = ("constant", "cosine", "linear")

# config key -> its choices (the order of hrjax.config.validate's checks)
CHOICES = {
    "loss.compose_order": COMPOSE_ORDERS,
    "loss.smoothness_normalization": SMOOTHNESS_NORMALIZATIONS,
    "loss.auto_mask_error": AUTO_MASK_ERRORS,
    "loss.masked_mean_over": MASKED_MEAN_OVER,
    "loss.loss_images": LOSS_IMAGES,
    "loss.batch_reduction": BATCH_REDUCTIONS,
    "loss.depth_upsampling": DEPTH_UPSAMPLINGS,
    "augment.filler": FILLERS,
    "augment.padding": PADDINGS,
    "augment.inverse_label": INVERSE_LABELS,
    "loss.augment_translation_distance": TRANSLATION_DISTANCES,
    "loss.augment_rotation_distance": ROTATION_DISTANCES,
    "augment.translation_units": TRANSLATION_UNITS,
    "augment.posenet_batchnorm": POSENET_BATCHNORMS,
    "data.dataset": DATASETS,
    "optim.schedule": LR_SCHEDULES,
}
