"""The generic affordance interface, its field readers, and the A.4.2 jam-spreading example."""

import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimex_jax.errors import InputError
from vimex_jax.geometry import voxels
from vimex_jax.grasp import GraspConfig, GraspContext, SceneCollision, infer_grasps
from vimex_jax.grasp.affordance import (
    Affordance,
    part_mass,
    run_affordance,
    sample_state_point,
    state_at,
)
from vimex_jax.grasp.visible import VISIBLE_GRASP

_EXAMPLE = pathlib.Path(__file__).resolve().parents[1] / "examples" / "jam_spreading.py"


@pytest.fixture(scope="module")
def jam():
    spec = importlib.util.spec_from_file_location("jam_spreading", _EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def slab(jam):
    return jam.slab_field()


def _np_lookup(field, array, x):
    idx = np.floor((x - np.asarray(field.grid.origin)) / np.asarray(field.grid.voxel_size)).astype(int)
    shape = np.asarray(field.state.shape)
    inside = np.all((idx >= 0) & (idx < shape), axis=-1)
    idx = np.clip(idx, 0, shape - 1)
    return np.where(inside, np.asarray(array)[idx[..., 0], idx[..., 1], idx[..., 2]], 0)


def test_jam_spreading_best_line_goes_from_jam_to_no_jam(jam, slab):
    ctx = jam.default_context()
    out = run_affordance(jam.JAM_SPREADING, slab, ctx, jax.random.key(0), 2048, top_k=5)
    lines = jax.tree.map(np.asarray, out.particles)
    # Reference: the A.4.2 density evaluated in NumPy on the same particles.
    state = np.asarray(slab.state)
    on = np.stack([_np_lookup(slab, state, x) == voxels.SURFACE for x in lines], axis=0).all(0)
    with np.errstate(divide="ignore"):
        ref = (
            np.log(_np_lookup(slab, slab.part_prob[jam.JAM_PLUS], lines.x1))
            + np.log(_np_lookup(slab, slab.part_prob[jam.JAM_MINUS], lines.x3))
            + 20.0 * np.linalg.norm(lines.x1 - lines.x3, axis=1)
        )
    ref = np.where(on, ref, -np.inf)
    ref = ref - np.logaddexp.reduce(ref)
    np.testing.assert_allclose(out.log_weight, ref, atol=1e-4)
    for i in np.asarray(out.best):
        assert lines.x1[i, 0] < 0 < lines.x3[i, 0]  # starts on jam+ (left), ends on jam- (right)
        assert np.isclose(lines.x2[i], 0.5 * (lines.x1[i] + lines.x3[i]), atol=1e-6).all()
    best = np.asarray(out.best)[0]
    finite = np.isfinite(ref)
    # Among strokes from the left half to the right half, the best is one of the longest.
    across = finite & (lines.x1[:, 0] < 0) & (lines.x3[:, 0] > 0)
    longest = np.linalg.norm(lines.x1 - lines.x3, axis=1)[across].max()
    assert np.linalg.norm(lines.x1[best] - lines.x3[best]) > 0.9 * longest
    assert jam.main(["--particles", "2048", "--top", "5"]) == 0  # same shapes: no recompilation


def test_run_affordance_matches_a_hand_normalised_reference(slab):
    def sample(key, field, context):
        return {"t": jax.random.uniform(key, ())}

    def log_density(field, context, x):
        # A weight t^power on [0, 0.5), zero above; 0/0 there is NaN and must read as -inf.
        t = x["t"]
        return jnp.where(t < 0.5, context * jnp.log(t), jnp.log(t - t) - jnp.log(t - t))

    aff = Affordance(sample, log_density, "power")
    out = run_affordance(aff, slab, 2.0, jax.random.key(1), 256, top_k=3)
    t = np.asarray(out.particles["t"])
    w = np.where(t < 0.5, t**2, 0.0)
    with np.errstate(divide="ignore"):
        np.testing.assert_allclose(out.log_weight, np.log(w / w.sum()), rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(out.best, np.argsort(-w, kind="stable")[:3])
    invalid = run_affordance(aff, slab._replace(valid=jnp.asarray(False)), 2.0, jax.random.key(1), 256)
    assert np.all(np.asarray(invalid.log_weight) == -np.inf)


def test_grasp_routine_is_an_affordance_instance(slab):
    """infer_grasps with only visible particles equals run_affordance on VISIBLE_GRASP."""
    field = slab._replace(metadata=jnp.where(slab.state[..., None] == voxels.SURFACE, 0.02, 0.0))
    cfg = GraspConfig(num_particles=64, visible_fraction=1.0, top_k=4)
    scene = SceneCollision(jnp.zeros((8, 3)), jnp.zeros(8, bool))
    key = jax.random.key(2)
    mixed = infer_grasps(field, scene.points, scene.valid, 0, key, cfg)
    ctx = GraspContext(scene, jnp.int32(0), cfg)
    direct = run_affordance(VISIBLE_GRASP, field, ctx, jax.random.split(key)[0], 64, top_k=4)
    np.testing.assert_allclose(mixed.pose, direct.particles.pose, atol=1e-6)
    np.testing.assert_allclose(mixed.log_weight, direct.log_weight, atol=1e-5)
    assert np.isfinite(np.asarray(direct.log_weight)).any()


def test_field_readers(slab):
    # Out of the grid is NULL; the jam- half's mean probability in a cube fully inside the
    # surface layer's slab of voxels is the hand-computed mix of layers.
    assert int(state_at(slab, jnp.array([1.0, 0.0, 0.4]))) == voxels.NULL
    origin, v = np.asarray(slab.grid.origin), float(slab.grid.voxel_size[0])
    centre = origin + (np.array([24, 12, 2]) + 0.5) * v  # a surface voxel on the right half
    # A cube of half-extent 1.5 voxels holds 3x3x3 voxels: z layers 1 (empty), 2 (surface,
    # p = 0.9), 3 (occluded, p = 0.3).
    mass = part_mass(slab, 1, jnp.asarray(centre, jnp.float32), 1.5 * v)
    assert np.isclose(mass, (9 * 0.9 + 9 * 0.3) / 27, rtol=1e-4)

    @jax.jit
    def draw_states(keys, field):
        points = jax.vmap(sample_state_point, in_axes=(0, None))(keys, field)
        return jax.vmap(state_at, in_axes=(None, 0))(field, points)

    assert np.all(np.asarray(draw_states(jax.random.split(jax.random.key(3), 200), slab)) == voxels.SURFACE)


def test_bad_arguments_raise_input_errors(jam, slab):
    ctx = jam.default_context()
    with pytest.raises(InputError, match="top_k"):
        run_affordance(jam.JAM_SPREADING, slab, ctx, jax.random.key(0), 8, top_k=9)
    with pytest.raises(InputError, match="num_particles"):
        run_affordance(jam.JAM_SPREADING, slab, ctx, jax.random.key(0), 0)
    with pytest.raises(InputError, match="part_sat"):
        run_affordance(jam.JAM_SPREADING, slab._replace(part_sat=slab.part_sat[:, :-1]), ctx, jax.random.key(0), 8)
    with pytest.raises(InputError, match="ObjectField"):
        run_affordance(jam.JAM_SPREADING, {"state": slab.state}, ctx, jax.random.key(0), 8)
