"""hrjax: 3D hierarchical refinement and augmentation for unsupervised depth and pose, in JAX."""

__version__ = "0.1.0"
