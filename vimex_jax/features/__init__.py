"""Featurizers: images → global and spatial descriptors (paper section 3).

``make_featurizer("classical")`` is the weight-free default; ``make_featurizer("dinov2_vitb14",
weights=DIR)`` the DINOv2 backbone. Both follow :class:`Featurizer` and return
:class:`Descriptors`; ``preprocess`` holds the section 4 crop/resize they share.
"""

from vimex_jax.features.base import Descriptors, Featurizer, grid_size, l2_normalize
from vimex_jax.features.classical import ClassicalConfig, ClassicalFeaturizer
from vimex_jax.features.registry import make_featurizer

__all__ = [
    "ClassicalConfig",
    "ClassicalFeaturizer",
    "Descriptors",
    "Featurizer",
    "grid_size",
    "l2_normalize",
    "make_featurizer",
]
