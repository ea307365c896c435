"""Frozen config dataclasses: static fields, pytree registration, validation and dotted-path edits.

A config is a frozen dataclass whose fields are numbers, tuples or nested configs. Registered
as a JAX pytree (:func:`register_config`), its numbers are traced (a jitted function taking it
reuses its compilation when they change) except the fields declared with :func:`static`, which
fix array shapes and so are part of the compilation's key. Nested configs are subtrees: their
own static fields stay static. The split is read from the dataclass fields, so it cannot drift
from them.

:func:`replace_path` replaces one leaf of a nested config by its dotted path
(``replace_path(config, "grasp.gripper.grip_force", 70.0)``), rebuilding every config on the way so
each one's ``__post_init__`` checks run again; :func:`number_paths` lists the paths of the
number fields a command line may set.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax

from vimex_jax.errors import InputError

_STATIC = "static"


def static(default: Any) -> Any:
    """A dataclass field that is static under ``jit`` (it fixes shapes; a change recompiles)."""
    return dataclasses.field(default=default, metadata={_STATIC: True})


def is_static(field: dataclasses.Field) -> bool:
    """Whether ``field`` was declared with :func:`static`."""
    return bool(field.metadata.get(_STATIC, False))


def register_config(cls: type) -> type:
    """Register the frozen dataclass ``cls`` as a pytree: :func:`static` fields as metadata,
    every other field as data (traced numbers, or nested configs as subtrees). Returns ``cls``,
    so it can decorate the class."""
    if not (dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen):
        raise TypeError(f"register_config needs a frozen dataclass, got {cls!r}")
    fields = dataclasses.fields(cls)
    jax.tree_util.register_dataclass(
        cls,
        data_fields=[f.name for f in fields if not is_static(f)],
        meta_fields=[f.name for f in fields if is_static(f)],
    )
    return cls


def is_number(value: Any) -> bool:
    """Whether ``value`` is a concrete Python number (not a bool, a tracer or a placeholder
    leaf, which appear when JAX rebuilds a config and are not checked)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_numbers(config: Any, prefix: str, positive: tuple[str, ...] = ()) -> None:
    """InputError naming ``prefix.field`` for a number field of ``config`` that is negative or
    NaN, or, for the fields named in ``positive``, not above 0. ``None`` fields are skipped."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if not is_number(value):
            continue
        if f.name in positive and not value > 0:
            raise InputError(f"{prefix}.{f.name} must be > 0, got {value}")
        if not value >= 0:
            raise InputError(f"{prefix}.{f.name} must be >= 0, got {value}")


def replace_path(config: Any, path: str, value: Any) -> Any:
    """``config`` with the field at the dotted ``path`` (``"a.b.c"``) set to ``value``, every
    config on the way rebuilt with :func:`dataclasses.replace` (so their checks run again).

    Raises InputError when a segment of ``path`` names no field of the dataclass it reaches, or
    when the path goes through a field that is not a dataclass; a value the config refuses
    raises whatever its ``__post_init__`` raises."""
    if not isinstance(path, str) or not path or any(not part for part in path.split(".")):
        raise InputError(f"config path must be dotted field names like 'a.b', got {path!r}")
    head, _, rest = path.partition(".")
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise InputError(f"config path {path!r}: {type(config).__name__} is not a config, it has no field {head!r}")
    names = [f.name for f in dataclasses.fields(config)]
    if head not in names:
        raise InputError(f"{type(config).__name__} has no field {head!r} (fields: {', '.join(names)})")
    if rest:
        inner = getattr(config, head)
        if not dataclasses.is_dataclass(inner):
            raise InputError(f"{type(config).__name__}.{head} is a {type(inner).__name__}, not a config: "
                             f"it has no field {rest!r}")
        try:
            value = replace_path(inner, rest, value)
        except InputError as err:
            if str(err).startswith(type(inner).__name__ + " has no field"):
                raise InputError(f"{type(config).__name__}.{head}: {err}") from None
            raise
    return dataclasses.replace(config, **{head: value})


def get_path(config: Any, path: str) -> Any:
    """The value at the dotted ``path`` of ``config``; InputError as :func:`replace_path` for a
    path naming no field."""
    value = config
    for i, part in enumerate(path.split(".")):
        if not dataclasses.is_dataclass(value) or part not in {f.name for f in dataclasses.fields(value)}:
            where = ".".join(path.split(".")[:i]) or type(config).__name__
            raise InputError(f"config path {path!r}: {where} has no field {part!r}")
        value = getattr(value, part)
    return value


def number_paths(config: Any, prefix: str = "") -> dict[str, type]:
    """Dotted path → type (int or float) of every number field of ``config`` and its nested
    configs, in field order (fields whose value is not a number, e.g. ``None`` or a tuple, are
    left out)."""
    out: dict[str, type] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out.update(number_paths(value, f"{prefix}{f.name}."))
        elif is_number(value):
            out[prefix + f.name] = type(value)
    return out
