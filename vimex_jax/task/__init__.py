"""TaskDescription: what a user tells the robot, built, edited, saved and loaded (paper section 4).

One :class:`TaskDescription` holds, for every object of the task: the positive exemplars' global
and spatial descriptors (with their image names), a reference to the negative store (path, its
featurizer identity and size), K of the any-top-K rule (and the cross-validation curve when it was
chosen that way), the user's decision on every negative that mining marked (keep / move to
positives / remove) and the negatives the user added; the parts annotated on the object
(section 4 / 5.2: annotation descriptors, mean, ``c_A``); its memory records (A.3.1) and, when
the object was scanned, its :class:`~vimex_jax.scan.Scan` (the surface, for completing the
hidden side at grasp time, with its samples' descriptors, metadata and, where given, part
labels). Task-wide: ``c_mean``, the featurizer identity and the descriptor size, and a format
version.

Edits take effect at once: :meth:`TaskDescription.arrays` always reflects the current state, as
the fixed-shape pytree (:class:`TaskArrays`) a compiled engine takes as an input.

On disk a task is a directory::

    TASK/manifest.json   everything readable: names, decisions, K, c_mean, c_A, the featurizer,
                         the shape and dtype of every array, the sha256 of every array file
    TASK/arrays/         an orbax-checkpoint (StandardCheckpointer) of the non-empty arrays

Saving is atomic (:func:`vimex_jax.storage.atomic_directory`): everything is written into
``.TASK.tmp-*`` next to the target and fsynced; an existing task is renamed aside to
``.TASK.old-*``, the new one renamed into place, and the old one removed. A crash at any point
leaves the previous version loadable (a crash between the two renames is repaired by
:meth:`TaskDescription.load`, which moves the aside copy back).

The package: :mod:`~vimex_jax.task.objects` (one object, identities),
:mod:`~vimex_jax.task.description` (editing), :mod:`~vimex_jax.task.arrays` (the padded
arrays), :mod:`~vimex_jax.task.persist` (the directory format).
"""

from vimex_jax.scan import Scan
from vimex_jax.task.arrays import TaskArrays, TaskCapacity, task_arrays
from vimex_jax.task.description import TaskDescription
from vimex_jax.task.objects import DECISIONS, DEFAULT_K, NegativeRef, ObjectDescription, describe_identity, identity_diff
from vimex_jax.task.persist import ARRAYS, FORMAT, FORMAT_VERSION, MANIFEST

__all__ = [
    "ARRAYS", "DECISIONS", "DEFAULT_K", "FORMAT", "FORMAT_VERSION", "MANIFEST", "NegativeRef", "ObjectDescription",
    "Scan", "TaskArrays", "TaskCapacity", "TaskDescription", "describe_identity", "identity_diff", "task_arrays",
]
