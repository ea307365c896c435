"""Part and metadata fields against a loop-by-loop NumPy reference and hand-computed answers."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimex_jax import fields
from vimex_jax.errors import InputError
from vimex_jax.features import preprocess
from vimex_jax.geometry import camera, voxels
from vimex_jax.geometry.voxels import NULL, OCCLUDED, SURFACE
from vimex_jax.memory import Memory

H, W = 20, 24
FX, FY, CX, CY = 30.0, 32.0, 11.3, 9.6
INTR = camera.intrinsics_from(fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H)
PATCH = STRIDE = 14
CFG = fields.FieldConfig(voxels.VoxelConfig((5, 4, 6), 0.02, 0.01, 0.05), PATCH, STRIDE, memory_chunk=8)


def scene(seed=0, dim=6, n_parts=3, n_rec=50):
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    depth = (0.6 + 0.05 * np.sin(u / 3.0 + seed) * np.cos(v / 4.0)).astype(np.float32)
    depth[4, 10] = np.nan
    depth[12, 7] = 0.0
    mask = ((u - 12) / 9.0) ** 2 + ((v - 10) / 7.0) ** 2 < 1
    spatial = rng.normal(size=(4, 5, dim)).astype(np.float32)
    spatial /= np.linalg.norm(spatial, axis=-1, keepdims=True)
    t = preprocess.CropTransform(jnp.array([2.0, -1.0]), jnp.array(3.0), jnp.array(True))
    means = rng.normal(size=(n_parts, dim)).astype(np.float32)
    parts = fields.PartSet(
        jnp.asarray(means), jnp.asarray(rng.normal(size=n_parts) * 0.3, jnp.float32), jnp.arange(n_parts) < n_parts - 1
    )
    mem = Memory(
        jnp.asarray(rng.normal(size=(n_rec, dim)), jnp.float32),
        jnp.asarray(rng.uniform(size=(n_rec, 2)), jnp.float32),
        jnp.arange(n_rec) < n_rec - 5,
    )
    return depth, mask, spatial, t, parts, mem


def reference(depth, mask, spatial, t, parts, mem, c_mean, cfg):
    """Section 5.2/5.3 written out voxel by voxel."""
    vc = cfg.voxels
    ok = np.isfinite(depth) & (depth > 0) & mask
    pts = np.zeros((H, W, 3))
    for i in range(H):
        for j in range(W):
            if ok[i, j]:
                z = float(depth[i, j])
                pts[i, j] = [(j - CX) * z / FX, (i - CY) * z / FY, z]
    lo = pts[ok].min(0) - vc.margin
    hi = pts[ok].max(0) + vc.margin + np.array([0, 0, vc.depth_margin])
    size = (hi - lo) / np.array(vc.shape)

    def normal(i, j):
        if not (0 < i < H - 1 and 0 < j < W - 1) or not (ok[i, j] and ok[i, j - 1] and ok[i, j + 1] and ok[i - 1, j] and ok[i + 1, j]):
            return np.zeros(3)
        n = np.cross(pts[i, j + 1] - pts[i, j - 1], pts[i + 1, j] - pts[i - 1, j])
        n /= np.linalg.norm(n)
        return -n if n @ pts[i, j] > 0 else n

    def bilinear(gx, gy):
        h, w = spatial.shape[:2]
        gx, gy = min(max(gx, 0.0), w - 1.0), min(max(gy, 0.0), h - 1.0)
        x0, y0 = min(int(np.floor(gx)), w - 2), min(int(np.floor(gy)), h - 2)
        ax, ay = gx - x0, gy - y0
        return (
            (1 - ax) * (1 - ay) * spatial[y0, x0] + ax * (1 - ay) * spatial[y0, x0 + 1]
            + (1 - ax) * ay * spatial[y0 + 1, x0] + ax * ay * spatial[y0 + 1, x0 + 1]
        )

    means, c_a, pvalid = (np.asarray(a) for a in parts)
    z_mem, r_mem, mvalid = (np.asarray(a) for a in mem)
    shape = vc.shape
    state = np.zeros(shape, int)
    prob = np.zeros((len(means),) + shape)
    meta = np.zeros(shape + (r_mem.shape[1],))
    normals = np.zeros(shape + (3,))
    for idx in np.ndindex(shape):
        x = lo + (np.array(idx) + 0.5) * size
        u, v = FX * x[0] / x[2] + CX, FY * x[1] / x[2] + CY
        col, row = int(np.round(u)), int(np.round(v))
        if not (x[2] > 0 and 0 <= col < W and 0 <= row < H and ok[row, col]):
            continue
        d = depth[row, col]
        if abs(x[2] - d) <= vc.depth_tolerance:
            state[idx] = SURFACE
            cx, cy = (u + 0.5 - float(t.offset[0])) * float(t.scale), (v + 0.5 - float(t.offset[1])) * float(t.scale)
            f = bilinear((cx - PATCH / 2) / STRIDE, (cy - PATCH / 2) / STRIDE)
            c = means @ f
            logits = z_mem[mvalid] @ f
            w = np.exp(logits - logits.max())
            meta[idx] = (w / w.sum()) @ r_mem[mvalid]
            normals[idx] = normal(row, col)
        elif x[2] > d + vc.depth_tolerance:
            state[idx] = OCCLUDED
            c = c_a
        else:
            continue
        z = np.exp(c_mean) + np.exp(c[pvalid]).sum()
        prob[(slice(None),) + idx] = np.where(pvalid, np.exp(c) / z, 0.0)
    return lo, size, state, prob, meta, normals


def test_object_field_equals_numpy_reference():
    depth, mask, spatial, t, parts, mem = scene()
    f = fields.object_field(jnp.asarray(depth), jnp.asarray(mask), INTR, jnp.asarray(spatial), t, parts, mem, 0.3, CFG)
    lo, size, state, prob, meta, normals = reference(depth, mask, spatial, t, parts, mem, 0.3, CFG)
    np.testing.assert_allclose(f.grid.origin, lo, atol=1e-6)
    np.testing.assert_allclose(f.grid.voxel_size, size, atol=1e-6)
    np.testing.assert_array_equal(f.state, state)
    assert {NULL, SURFACE, OCCLUDED} <= set(np.unique(state))
    np.testing.assert_allclose(f.part_prob, prob, atol=1e-5)
    np.testing.assert_allclose(f.metadata, meta, atol=1e-5)
    np.testing.assert_allclose(f.normals, normals, atol=1e-5)
    sat = np.pad(np.cumsum(np.cumsum(np.cumsum(prob * size.prod(), 1), 2), 3), ((0, 0), (1, 0), (1, 0), (1, 0)))
    np.testing.assert_allclose(f.part_sat, sat, atol=1e-9)
    assert bool(f.valid)


def test_probabilities_with_the_c_mean_term_sum_to_one():
    depth, mask, spatial, t, parts, mem = scene(seed=1)
    c_mean = 0.25
    f = fields.object_field(jnp.asarray(depth), jnp.asarray(mask), INTR, jnp.asarray(spatial), t, parts, mem, c_mean, CFG)
    p = np.asarray(f.part_prob, np.float64)
    state = np.asarray(f.state)
    rest = 1.0 - p.sum(0)  # exp(c_mean) / Z, the "no part" share
    on = state != NULL
    assert np.all(rest[on] > 0) and np.all(rest[on] < 1)
    np.testing.assert_array_equal(p[:, ~on], 0.0)
    # On occluded voxels p_n / (exp(c_mean)/Z) = exp(c_A,n − c_mean) exactly.
    occ = state == OCCLUDED
    c_a = np.asarray(parts.c_A)
    for n in range(2):
        np.testing.assert_allclose(p[n][occ] / rest[occ], np.exp(c_a[n] - c_mean), rtol=1e-5)
    np.testing.assert_array_equal(p[2], 0.0)  # the padded part


def test_padded_parts_do_not_change_the_others():
    depth, mask, spatial, t, parts, mem = scene(seed=2)
    args = (jnp.asarray(depth), jnp.asarray(mask), INTR, jnp.asarray(spatial), t)
    full = fields.object_field(*args, parts, mem, 0.1, CFG)
    trimmed = fields.PartSet(parts.means[:2], parts.c_A[:2], parts.valid[:2])
    small = fields.object_field(*args, trimmed, mem, 0.1, CFG)
    np.testing.assert_allclose(full.part_prob[:2], small.part_prob, atol=1e-7)


def test_fully_occluded_part_lives_behind_the_surface_and_box_mass():
    depth, mask, spatial, t, parts, mem = scene(seed=3, dim=6)
    spatial = spatial.copy()
    spatial[..., 4:] = 0.0  # the scene never shows dims 4, 5 ...
    means = np.zeros((2, 6), np.float32)
    means[0, :4] = [0.5, -0.5, 0.5, 0.5]
    means[1, 4] = 1.0  # ... which is all part 1 is made of: its surface score is exactly 0
    parts = fields.PartSet(jnp.asarray(means), jnp.array([0.0, 0.8]), jnp.array([True, True]))
    c_mean = 0.2
    f = fields.object_field(jnp.asarray(depth), jnp.asarray(mask), INTR, jnp.asarray(spatial), t, parts, mem, c_mean, CFG)
    state, p1 = np.asarray(f.state), np.asarray(f.part_prob[1])
    occ = state == OCCLUDED
    expect_occ = np.exp(0.8) / (np.exp(c_mean) + np.exp(0.0) + np.exp(0.8))
    np.testing.assert_allclose(p1[occ], expect_occ, rtol=1e-5)
    surf = state == SURFACE
    p0 = np.asarray(f.part_prob[0])  # p0 / p1 = exp(c_0 − 0)
    np.testing.assert_allclose(p1[surf], 1.0 / (np.exp(c_mean) + 1.0 + p0[surf] / p1[surf]), rtol=1e-4)
    assert p1[occ].min() > p1[surf].max()
    # Box mass ∫_V p dx from the summed-area table equals the direct sum over voxel centres.
    centers = np.asarray(voxels.voxel_centers(f.grid, CFG.voxels.shape))
    vol = float(np.prod(np.asarray(f.grid.voxel_size)))
    rng = np.random.default_rng(0)
    lo, hi = centers.reshape(-1, 3).min(0), centers.reshape(-1, 3).max(0)
    for _ in range(20):
        c = rng.uniform(lo, hi).astype(np.float32)
        h = rng.uniform(0.005, 0.2, 3).astype(np.float32)
        inside = np.all(np.abs(centers - c) <= h, axis=-1)
        got = voxels.box_sum(f.part_sat[1], f.grid, jnp.asarray(c), jnp.asarray(h))
        assert float(got) == pytest.approx(p1[inside].sum() * vol, rel=1e-4, abs=1e-12)


def test_part_probability_2d():
    _, _, spatial, _, parts, _ = scene(seed=4)
    p = np.asarray(fields.part_probability_2d(jnp.asarray(spatial), parts, -0.1))
    means, c_a, valid = (np.asarray(a) for a in parts)
    for r in range(spatial.shape[0]):
        for c in range(spatial.shape[1]):
            e = np.exp(means @ spatial[r, c]) * valid
            np.testing.assert_allclose(p[:, r, c], e / (np.exp(-0.1) + e.sum()), rtol=1e-5)
    with pytest.raises(InputError, match="parts.means"):
        fields.part_probability_2d(jnp.zeros((2, 2, 5)), parts, 0.0)


def test_chunked_metadata_softmax_equals_unchunked():
    rng = np.random.default_rng(5)
    q = jnp.asarray(rng.normal(size=(9, 4)), jnp.float32)
    mem = Memory(
        jnp.asarray(rng.normal(size=(23, 4)) * 20.0, jnp.float32),  # large logits: needs the running max
        jnp.asarray(rng.uniform(size=(23, 3)), jnp.float32),
        jnp.asarray(rng.uniform(size=23) < 0.7),
    )
    whole = fields.expected_metadata(q, mem, chunk=23)
    for chunk in (1, 5, 7, 64):
        np.testing.assert_allclose(fields.expected_metadata(q, mem, chunk=chunk), whole, rtol=1e-5, atol=1e-6)
    ok = np.asarray(mem.valid)
    logits = np.asarray(q, np.float64) @ np.asarray(mem.descriptors, np.float64)[ok].T
    w = np.exp(logits - logits.max(1, keepdims=True))
    np.testing.assert_allclose(whole, (w / w.sum(1, keepdims=True)) @ np.asarray(mem.metadata)[ok], rtol=1e-4, atol=1e-5)
    assert np.all(np.isfinite(whole))
    none = mem._replace(valid=jnp.zeros(23, bool))
    np.testing.assert_array_equal(fields.expected_metadata(q, none, chunk=5), 0.0)


def test_object_field_chunking_does_not_change_metadata():
    depth, mask, spatial, t, parts, mem = scene(seed=6)
    args = (jnp.asarray(depth), jnp.asarray(mask), INTR, jnp.asarray(spatial), t, parts, mem, 0.0)
    a = fields.object_field(*args, CFG)
    assert 5 < int((a.state == SURFACE).sum()) < CFG.surface_block
    # Many record chunks in one voxel block vs one record chunk over several voxel blocks.
    b = fields.object_field(*args, fields.FieldConfig(CFG.voxels, PATCH, STRIDE, memory_chunk=1000, surface_block=5))
    np.testing.assert_allclose(a.metadata, b.metadata, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(b.metadata)[np.asarray(b.state) != SURFACE], 0.0)


def test_vmap_over_objects_equals_loop_and_compiles_once():
    depth, mask, spatial, t, parts, mem = scene(seed=7)
    masks = np.stack([mask, mask & (np.arange(W) < 12)[None, :], np.zeros_like(mask)])
    spatials = np.stack([spatial, spatial[::-1], spatial])
    ts = preprocess.CropTransform(jnp.array([[2.0, -1.0], [0.0, 0.0], [1.0, 1.0]]), jnp.array([3.0, 2.5, 1.0]), jnp.array([True, True, True]))

    def one(d, m, s, tt):
        return fields.object_field.__wrapped__(d, m, INTR, s, tt, parts, mem, 0.2, CFG)

    @chex.assert_max_traces(n=1)
    def objects(d, ms, ss, tts):
        return jax.vmap(one, in_axes=(None, 0, 0, 0))(d, ms, ss, tts)

    batched = jax.jit(objects)
    out = batched(jnp.asarray(depth), jnp.asarray(masks), jnp.asarray(spatials), ts)
    for i in range(3):
        ti = jax.tree_util.tree_map(lambda a: a[i], ts)
        single = fields.object_field(jnp.asarray(depth), jnp.asarray(masks[i]), INTR, jnp.asarray(spatials[i]), ti, parts, mem, 0.2, CFG)
        for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[i], out))):
            np.testing.assert_allclose(a, b, atol=1e-6)
    # A new scene of the same shape reuses the compiled function.
    batched(jnp.asarray(depth[::-1].copy()), jnp.asarray(masks), jnp.asarray(spatials), ts)
    # The empty mask is a padding slot: invalid, all null, nothing NaN.
    assert not bool(out.valid[2])
    np.testing.assert_array_equal(out.state[2], NULL)
    for leaf in jax.tree_util.tree_leaves(out):
        assert np.all(np.isfinite(leaf))


def test_object_field_input_errors():
    depth, mask, spatial, t, parts, mem = scene()
    with pytest.raises(InputError, match="depth has shape"):
        fields.object_field(jnp.asarray(depth[:, :-1]), jnp.asarray(mask), INTR, jnp.asarray(spatial), t, parts, mem, 0.0, CFG)
    with pytest.raises(InputError, match="parts.means"):
        fields.object_field(jnp.asarray(depth), jnp.asarray(mask), INTR, jnp.asarray(spatial[..., :5]), t, parts, mem, 0.0, CFG)
    with pytest.raises(InputError, match="memory descriptors"):
        bad = mem._replace(descriptors=mem.descriptors[:, :5])
        fields.object_field(jnp.asarray(depth), jnp.asarray(mask), INTR, jnp.asarray(spatial), t, parts, bad, 0.0, CFG)
    with pytest.raises(InputError, match="memory_chunk"):
        fields.FieldConfig(memory_chunk=0)
    with pytest.raises(InputError, match="surface_block"):
        fields.FieldConfig(surface_block=0)


@pytest.mark.slow
def test_full_size_field_metadata_against_direct_softmax():
    """640x480 scene, 32³ grid, D = 384, 10⁴ records: spot-check surface voxels directly."""
    h_img, w_img, dim, m_rec = 480, 640, 384, 10_000
    intr = camera.intrinsics_from(fx=600.0, fy=600.0, cx=319.5, cy=239.5, width=w_img, height=h_img)
    rng = np.random.default_rng(8)
    v, u = np.mgrid[0:h_img, 0:w_img]
    depth = (0.7 + 0.05 * np.sin(u / 30.0)).astype(np.float32)
    mask = ((u - 320) / 80.0) ** 2 + ((v - 240) / 60.0) ** 2 < 1
    spatial = rng.normal(size=(16, 16, dim)).astype(np.float32)
    spatial /= np.linalg.norm(spatial, axis=-1, keepdims=True)
    t = preprocess.CropTransform(jnp.array([240.0, 160.0]), jnp.array(224 / 160.0), jnp.array(True))
    parts = fields.PartSet(jnp.asarray(rng.normal(size=(2, dim)) / 8, jnp.float32), jnp.zeros(2), jnp.ones(2, bool))
    mem = Memory(
        jnp.asarray(rng.normal(size=(m_rec, dim)), jnp.float32),
        jnp.asarray(rng.uniform(size=(m_rec, 1)), jnp.float32),
        jnp.arange(m_rec) < m_rec - 17,
    )
    cfg = fields.FieldConfig(memory_chunk=1024, surface_block=256)
    f = fields.object_field(jnp.asarray(depth), jnp.asarray(mask), intr, jnp.asarray(spatial), t, parts, mem, 0.1, cfg)
    state = np.asarray(f.state)
    surf = np.argwhere(state == SURFACE)
    assert len(surf) > 256  # several voxel blocks
    view = voxels.view_voxels(f.grid, cfg.voxels.shape, jnp.asarray(depth), jnp.asarray(mask), intr)
    gxy = np.asarray(camera.pixel_to_grid(t, view.uv, 14, 14))
    z_ok = np.asarray(mem.descriptors, np.float64)[np.asarray(mem.valid)]
    r_ok = np.asarray(mem.metadata, np.float64)[np.asarray(mem.valid)]
    for idx in surf[rng.choice(len(surf), 20, replace=False)]:
        fx = np.asarray(camera.sample_grid(jnp.asarray(spatial), jnp.asarray(gxy[tuple(idx)])), np.float64)
        logits = z_ok @ fx
        w = np.exp(logits - logits.max())
        np.testing.assert_allclose(f.metadata[tuple(idx)], (w / w.sum()) @ r_ok, rtol=1e-3, atol=1e-4)
