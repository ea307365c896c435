"""One object of a task (:class:`ObjectDescription`), its negative-store reference, and the
featurizer-identity comparisons every task check uses."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from vimex_jax.memory import Memory
from vimex_jax.scan import Scan
from vimex_jax.scribbles import Part

# The paper's any-top-K needs K ≥ 1; with ~5 positive exemplars per instance (section 4) a
# positive among the 5 nearest of 10⁶ negatives is already a strong signal. --cross-validate
# replaces it with the value chosen on (D_pos, D_neg).
DEFAULT_K = 5
DECISIONS = ("keep", "positive", "remove")


@dataclasses.dataclass(frozen=True)
class NegativeRef:
    """Where an object's negatives live: a store path, the store's featurizer identity and size."""

    path: str
    featurizer: dict
    count: int

    @classmethod
    def of(cls, store, path: str | Path) -> "NegativeRef":
        """Reference to an open ``NegativeStore``."""
        return cls(str(Path(path).resolve()), dict(store.featurizer_identity), int(len(store)))


@dataclasses.dataclass
class ObjectDescription:
    """One object of a task. Arrays are NumPy float32; P = h·w patches, D the descriptor size.

    ``scan`` is the object's scanned surface with what was measured on its samples (a host
    :class:`~vimex_jax.scan.Scan`: optional parts None, part labels by part name), or None when
    the object was not scanned; :meth:`TaskDescription.set_shape
    <vimex_jax.task.TaskDescription.set_shape>` and ``set_shape_parts`` fill it.
    """

    name: str
    image_names: list[str]
    glb: np.ndarray  # (n, D)
    spatial: np.ndarray  # (n, P, D)
    negatives: NegativeRef | None = None
    k: int = DEFAULT_K
    k_curve: list[tuple[int, float]] | None = None
    decisions: dict[int, str] = dataclasses.field(default_factory=dict)
    negative_names: list[str] = dataclasses.field(default_factory=list)
    neg_glb: np.ndarray | None = None  # (m, D) user-added negatives
    neg_spatial: np.ndarray | None = None  # (m, P, D)
    parts: dict[str, Part] = dataclasses.field(default_factory=dict)
    memory: Memory | None = None
    scan: Scan | None = None

    @property
    def excluded(self) -> list[int]:
        """Store indices the engine must not count as negatives (removed, or moved to positives)."""
        return sorted(i for i, d in self.decisions.items() if d != "keep")


_IDENTITY_KEYS = ("name", "dim", "patch_size", "stride", "image_size", "grid")


def describe_identity(ident: dict) -> str:
    """A featurizer identity in one readable phrase, for error messages."""
    return f"{ident.get('name')!r} (dim {ident.get('dim')}, stride {ident.get('stride')}, image size {ident.get('image_size')})"


def identity_diff(a: dict, b: dict) -> str:
    """'' when two featurizer identities agree, else which keys differ and how."""
    keys = sorted(set(a) | set(b), key=lambda k: (_IDENTITY_KEYS.index(k) if k in _IDENTITY_KEYS else 99, k))
    diffs = [f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in keys if _norm(a.get(k)) != _norm(b.get(k))]
    return "; ".join(diffs)


def _norm(v):
    return list(v) if isinstance(v, tuple) else v
