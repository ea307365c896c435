"""The DINOv2 backbone (paper section 3): Flax NNX model, checkpoint converter, interpolation.

    from vimex_jax.backbone import convert, dinov2
    config, params = convert.load("dinov2_vitb14_pretrain.pth")   # torch-hub or transformers file
    out = dinov2.apply(config, params, images, stride=7)           # cls, patches, registers, ...

Submodules: ``dinov2`` (model, configs, :func:`~vimex_jax.backbone.dinov2.apply`), ``convert``
(state dicts → params), ``interpolate`` (PyTorch-exact position-embedding resampling).
"""
