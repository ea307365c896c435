"""Convex pieces: their meshes are the solids they name, and objects built from them rest on the table."""

import numpy as np
import pytest

from vimex_jax.errors import InputError
from vimex_jax.sim.objects import PartStyle
from vimex_jax.sim.pieces import (
    SEGMENTS,
    Piece,
    align_z,
    center_of_mass,
    from_pieces,
    mass,
    mesh_volume,
    piece_mesh,
    rotation,
    translation,
)

STYLE = PartStyle((0.8, 0.1, 0.1), (0.9, 0.9, 0.9))


def _polygon_area(r):
    return 0.5 * SEGMENTS * r * r * np.sin(2 * np.pi / SEGMENTS)


def test_piece_meshes_are_closed_outward_solids_of_the_named_size():
    turn = rotation((1, 1, 0), 0.7, at=(0.1, 0.0, 0.0))
    cases = [
        (Piece("box", (0.02, 0.03, 0.05), turn, 0), 0.04 * 0.06 * 0.1),
        (Piece("cylinder", (0.01, 0.05), align_z((1, 0, 0), (0.0, 0.2, 0.0)), 0), _polygon_area(0.01) * 0.1),
        (Piece("hull", (), turn, 0, points=np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [0.01, 0.01, 0.01]])),
         0.1 ** 3 / 6),
    ]
    for piece, volume in cases:
        mesh = piece_mesh(piece)
        got, centroid = mesh_volume(mesh)
        assert got == pytest.approx(volume, rel=1e-6)  # positive: the winding is outward
        # Closed: every edge is shared by exactly two triangles, once in each direction.
        edges = np.concatenate([mesh.triangles[:, [0, 1]], mesh.triangles[:, [1, 2]], mesh.triangles[:, [2, 0]]])
        assert len({tuple(e) for e in edges}) == len(edges)
        assert {tuple(e) for e in edges} == {tuple(e[::-1]) for e in edges}
    # The box's centroid is its pose's origin; the cylinder's axis runs along x.
    np.testing.assert_allclose(mesh_volume(piece_mesh(cases[0][0]))[1], turn[:3, 3], atol=1e-9)
    cyl = piece_mesh(cases[1][0]).vertices
    np.testing.assert_allclose([cyl[:, 0].min(), cyl[:, 0].max()], [-0.05, 0.05], atol=1e-9)
    # A capsule is its cylinder plus a (faceted) ball, within the facets' loss.
    cap = mesh_volume(piece_mesh(Piece("capsule", (0.01, 0.03), np.eye(4), 0)))[0]
    assert 0.9 * (np.pi * 1e-4 * 0.06 + 4 / 3 * np.pi * 1e-6) < cap < np.pi * 1e-4 * 0.06 + 4 / 3 * np.pi * 1e-6


def test_objects_from_pieces_rest_on_the_table_with_their_mass_and_centre():
    pieces = [Piece("box", (0.02, 0.02, 0.05), translation(z=-0.3), 0),
              Piece("box", (0.05, 0.01, 0.01), translation(0.07, 0.0, -0.3), 1)]
    obj = from_pieces("tool", "tool_0", ("body", "handle"), (STYLE, STYLE), pieces, 1000.0)
    assert obj.vertices[:, 2].min() == pytest.approx(0.0)
    assert obj.num_components == 2 and obj.part_names == ("body", "handle")
    np.testing.assert_array_equal(np.unique(obj.triangle_parts[obj.triangle_components == 1]), [1])
    # The pieces moved with the mesh: the body's box now stands on z = 0.
    assert piece_mesh(obj.pieces[0]).vertices[:, 2].min() == pytest.approx(0.0)
    volumes = np.array([0.04 * 0.04 * 0.1, 0.1 * 0.02 * 0.02])
    assert mass(obj) == pytest.approx(1000.0 * volumes.sum())
    expected = (volumes[0] * np.array([0, 0, 0.05]) + volumes[1] * np.array([0.07, 0, 0.05])) / volumes.sum()
    np.testing.assert_allclose(center_of_mass(obj), expected, atol=1e-9)


def test_bad_pieces_are_refused_by_name():
    with pytest.raises(InputError, match="piece kind"):
        Piece("sphere", (0.1,), np.eye(4), 0)
    with pytest.raises(InputError, match="a box piece takes 3 positive sizes"):
        Piece("box", (0.1, 0.1), np.eye(4), 0)
    with pytest.raises(InputError, match="rigid"):
        Piece("box", (0.1, 0.1, 0.1), 2 * np.eye(4), 0)
    with pytest.raises(InputError, match="hull piece needs points"):
        Piece("hull", (), np.eye(4), 0, points=np.zeros((3, 3)))
    box = Piece("box", (0.1, 0.1, 0.1), np.eye(4), 2)
    with pytest.raises(InputError, match="names part 2"):
        from_pieces("x", "x", ("a", "b"), (STYLE, STYLE), [box], 1000.0)
    with pytest.raises(InputError, match="density"):
        from_pieces("x", "x", ("a",), (STYLE,), [Piece("box", (0.1, 0.1, 0.1), np.eye(4), 0)], 0.0)
    with pytest.raises(InputError, match="not made of convex pieces"):
        from vimex_jax.sim import make_object

        mass(make_object("mug_red"))
