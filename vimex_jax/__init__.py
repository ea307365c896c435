"""vimex_jax: Vimex task descriptions for vision-based robotics, in JAX.

See README.md for the two commands that get you started and docs/design.md for the design.
The stages: ``backbone`` (DINOv2), ``features`` (featurizers), ``recognition`` (OT distance,
any-top-K, negative stores), ``geometry`` and ``fields`` (3D part and metadata fields),
``memory`` (records), ``grasp`` (particle filters), ``task`` (saved task descriptions),
``engine`` (the compiled scene → grasps path) and ``sim`` (synthetic scenes with ground truth).
"""

__version__ = "0.1.0"
