"""The scan's distance field: its values against exact signed distances, its lookup, thin walls."""

import jax
import jax.numpy as jnp
import numpy as np
import open3d as o3d
import pytest

from vimex_jax.errors import InputError
from vimex_jax.geometry import distance_field as df
from vimex_jax.memory import shape_model

SIZE = (0.04, 0.05, 0.06)


def _box_sdf(x):
    """Exact signed distance to the box [0, SIZE]."""
    q = np.abs(x - np.asarray(SIZE) / 2) - np.asarray(SIZE) / 2
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


@pytest.fixture(scope="module")
def box():
    model = shape_model(o3d.geometry.TriangleMesh.create_box(*SIZE), 4096)
    return model, jax.tree.map(jnp.asarray, df.build_field(*model, size=40))


def _tube(count=8192, outer=0.04, inner=0.037, height=0.08, seed=0):
    """Samples of a tube with a 3 mm wall (a cup without its floor): outer and inner walls
    (the inner normals point to the axis) and the two rims, by area."""
    rng = np.random.default_rng(seed)
    areas = np.array([2 * np.pi * outer * height, 2 * np.pi * inner * height,
                      np.pi * (outer**2 - inner**2), np.pi * (outer**2 - inner**2)])
    part = rng.choice(4, count, p=areas / areas.sum())
    phi = rng.uniform(0, 2 * np.pi, count)
    radial = np.stack([np.cos(phi), np.sin(phi), np.zeros(count)], 1)
    r = np.where(part == 0, outer, np.where(part == 1, inner, np.sqrt(rng.uniform(inner**2, outer**2, count))))
    z = np.where(part == 2, 0.0, np.where(part == 3, height, rng.uniform(0, height, count)))
    points = r[:, None] * radial + z[:, None] * np.array([0, 0, 1.0])
    normals = np.select([part[:, None] == 0, part[:, None] == 1, part[:, None] == 2],
                        [radial, -radial, np.broadcast_to([0, 0, -1.0], (count, 3))], np.broadcast_to([0, 0, 1.0], (count, 3)))
    return points, normals, np.full(count, areas.sum() / count), np.ones(count, bool)


def _tube_sdf(x, outer=0.04, inner=0.037, height=0.08):
    r = np.linalg.norm(x[:, :2], axis=1)
    d = np.stack([np.maximum(r - outer, inner - r), np.maximum(-x[:, 2], x[:, 2] - height)], 1)
    return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0)


def _nodes(field):
    g = field.distance.shape[0]
    axes = [np.asarray(field.origin)[i] + np.asarray(field.spacing)[i] * np.arange(g) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def test_box_field_nodes_hold_the_signed_distance(box):
    _, field = box
    truth = _box_sdf(_nodes(field))
    got = np.asarray(field.distance).reshape(-1)
    # The surface of discs is within a sample's reach of the box: a millimetre or so near it,
    # twice that far out, where an eighth of the samples measures.
    error = np.abs(got - truth)
    assert np.percentile(error[np.abs(truth) < 0.01], 99) < 1e-3 and np.percentile(error, 99) < 2.5e-3
    clear = np.abs(truth) > 1.5e-3
    assert np.mean(np.sign(got[clear]) == np.sign(truth[clear])) > 0.999
    assert np.all(np.asarray(field.origin) <= -0.03 + 1e-6)  # the margin around the box


def test_lookup_reads_distance_normal_and_gradient_near_the_box(box):
    model, field = box
    rng = np.random.default_rng(0)
    pick = rng.integers(0, len(model.points), 500)
    offset = rng.uniform(-0.004, 0.004, 500)
    x = model.points[pick] + offset[:, None] * model.normals[pick]
    d, n, found = (np.asarray(a) for a in df.lookup(field, jnp.asarray(x, jnp.float32)))
    assert found.all()
    # Away from the box's edges the nearest face is the sample's own.
    flat = np.array([np.sort(np.abs(np.abs(p - np.asarray(SIZE) / 2) - np.asarray(SIZE) / 2))[1] >= 0.006
                     for p in model.points[pick]])
    assert flat.sum() > 200
    np.testing.assert_allclose(d[flat], _box_sdf(x[flat]), atol=2e-4)
    assert np.mean(np.sum(n[flat] * model.normals[pick][flat], 1) > 0.9999) > 0.98
    # The distance's gradient is the normal there (but where a corner's nearest disc is a
    # neighbour's, whose rim it reaches: a few per cent).
    grad = np.asarray(jax.vmap(jax.grad(lambda p: df.lookup(field, p[None])[0][0]))(jnp.asarray(x[flat], jnp.float32)))
    off = np.linalg.norm(grad - model.normals[pick][flat], axis=1)
    assert np.all(np.isfinite(grad)) and np.median(off) < 0.01 and np.percentile(off, 90) < 0.05


def test_points_off_the_grid_read_the_box_and_are_pulled_back(box):
    _, field = box
    far = np.array([[0.02, 0.025, 0.2], [-0.3, 0.02, 0.03]], np.float32)
    d, _, found = (np.asarray(a) for a in df.lookup(field, jnp.asarray(far)))
    assert not found.any()
    np.testing.assert_allclose(d, _box_sdf(far), rtol=0.05)
    # An empty scan: everything far and finite.
    empty = df.build_field(np.zeros((4, 3)), np.zeros((4, 3)), np.ones(4), np.zeros(4, bool), size=4)
    d, n, _ = (np.asarray(a) for a in df.lookup(jax.tree.map(jnp.asarray, empty), jnp.zeros((3, 3))))
    assert np.all(d >= df.FAR) and np.all(np.isfinite(d)) and np.all(np.isfinite(n))


def test_a_thin_wall_keeps_its_sign_and_its_two_faces_apart():
    """A 3 mm tube wall on a grid 3 mm apart: its nodes carry the right sign, and a point near
    the wall read from outside measures the outer face, from the axis the inner one."""
    field = jax.tree.map(jnp.asarray, df.build_field(*_tube(), size=48))
    assert float(np.max(field.spacing)) > 0.003 - 1e-4  # the wall is not thicker than a cell
    nodes = _nodes(field)
    truth, got = _tube_sdf(nodes), np.asarray(field.distance).reshape(-1)
    clear = np.abs(truth) > 1.5e-3
    assert np.mean(np.sign(got[clear]) == np.sign(truth[clear])) > 0.995
    rng = np.random.default_rng(1)
    phi, z = rng.uniform(0, 2 * np.pi, 400), rng.uniform(0.01, 0.07, 400)
    radial = np.stack([np.cos(phi), np.sin(phi), np.zeros(400)], 1)
    delta = rng.uniform(-0.001, 0.002, 400)
    outside = (0.04 + delta)[:, None] * radial + z[:, None] * np.array([0, 0, 1.0])
    inside = (0.037 - delta)[:, None] * radial + z[:, None] * np.array([0, 0, 1.0])
    d_out, n_out, f_out = df.lookup(field, jnp.asarray(outside, jnp.float32), jnp.asarray(-radial, jnp.float32))
    d_in, n_in, f_in = df.lookup(field, jnp.asarray(inside, jnp.float32), jnp.asarray(radial, jnp.float32))
    assert np.all(f_out) and np.all(f_in)
    for d in (d_out, d_in):  # random samples on a curved wall: a fraction of a millimetre
        error = np.abs(np.asarray(d) - delta)
        assert np.percentile(error, 90) < 3e-4 and error.max() < 1.5e-3
    assert np.all(np.sum(np.asarray(n_out) * radial, 1) > 0.99) and np.all(np.sum(np.asarray(n_in) * radial, 1) < -0.99)
    # Without the view the two faces blend: the reading is off several times as much.
    d_blind, _, _ = df.lookup(field, jnp.asarray(outside, jnp.float32))
    blind = np.percentile(np.abs(np.asarray(d_blind) - delta), 90)
    assert blind > 2 * np.percentile(np.abs(np.asarray(d_out) - delta), 90)


def test_build_field_refuses_bad_input():
    p = np.zeros((5, 3))
    with pytest.raises(InputError, match="size"):
        df.build_field(p, p, np.ones(5), np.ones(5, bool), size=1)
    with pytest.raises(InputError, match="points"):
        df.build_field(p, p[:4], np.ones(5), np.ones(5, bool))
