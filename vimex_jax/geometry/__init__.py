"""3D geometry of RGB-D scenes (paper section 5.2).

``camera``: intrinsics, depth loading, back-projection, normals, object boxes, patch-grid
sampling. ``se3``: 4x4 pose helpers on jaxlie. ``voxels``: voxel grids over an object's box,
voxel classification (surface / occluded / null) and summed-area tables.
"""
