"""Frozen config helpers: static fields, pytree registration, dotted-path replacement."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from vimex_jax.configs import check_numbers, get_path, number_paths, register_config, replace_path, static
from vimex_jax.errors import InputError


@register_config
@dataclasses.dataclass(frozen=True)
class Inner:
    weight: float = 1.0
    count: int = static(3)

    def __post_init__(self):
        check_numbers(self, "Outer.inner", positive=("weight",))


@register_config
@dataclasses.dataclass(frozen=True)
class Outer:
    size: int = static(4)
    scale: float = 2.0
    inner: Inner = Inner()
    label: tuple = (1, 2)


def test_static_fields_are_metadata_and_the_rest_traced():
    leaves, treedef = jax.tree_util.tree_flatten(Outer())
    assert leaves == [2.0, 1.0, 1, 2]  # scale, inner.weight, label's items; size and count are static
    assert jax.tree_util.tree_unflatten(treedef, leaves) == Outer()
    calls = []

    @jax.jit
    def f(config):
        calls.append(None)
        return jnp.zeros(config.size + config.inner.count) * config.scale * config.inner.weight

    assert f(Outer()).shape == (7,)
    f(Outer(scale=5.0, inner=Inner(weight=3.0)))  # traced numbers: no new compilation
    assert len(calls) == 1
    assert f(Outer(inner=Inner(count=1))).shape == (5,)  # a static one recompiles
    assert len(calls) == 2
    assert hash(Outer()) == hash(Outer()) and Outer() != Outer(inner=Inner(weight=2.0))


def test_register_config_refuses_a_mutable_dataclass():
    @dataclasses.dataclass
    class Loose:
        a: float = 1.0

    with pytest.raises(TypeError, match="frozen dataclass"):
        register_config(Loose)


def test_replace_path_rebuilds_every_config_on_the_way():
    base = Outer()
    out = replace_path(base, "inner.weight", 5.0)
    assert out.inner.weight == 5.0 and out.inner.count == 3 and out.scale == 2.0
    assert base.inner.weight == 1.0  # the original is untouched
    assert replace_path(base, "scale", 0.5).scale == 0.5
    assert get_path(out, "inner.weight") == 5.0
    # The nested config's own checks run again and name the field's path.
    with pytest.raises(InputError, match=r"Outer\.inner\.weight must be > 0, got -1"):
        replace_path(base, "inner.weight", -1.0)


@pytest.mark.parametrize("path, message", [
    ("nope", "Outer has no field 'nope'"),
    ("inner.nope", "Outer.inner: Inner has no field 'nope'"),
    ("scale.x", "Outer.scale is a float, not a config"),
    ("inner..weight", "dotted field names"),
    ("", "dotted field names"),
])
def test_replace_path_names_an_unknown_path(path, message):
    with pytest.raises(InputError, match=message):
        replace_path(Outer(), path, 1.0)


def test_number_paths_lists_the_nested_numbers():
    assert number_paths(Outer()) == {"size": int, "scale": float, "inner.weight": float, "inner.count": int}
    with pytest.raises(InputError, match="inner has no field 'x'"):
        get_path(Outer(), "inner.x")


def test_check_numbers_refuses_negative_and_nan():
    with pytest.raises(InputError, match=r"Outer\.inner\.weight must be > 0, got 0"):
        Inner(weight=0.0)
    with pytest.raises(InputError, match=r"Outer\.inner\.count must be >= 0, got -2"):
        Inner(count=-2)
    with pytest.raises(InputError, match=r"Outer\.inner\.weight must be > 0, got nan"):
        Inner(weight=float("nan"))
