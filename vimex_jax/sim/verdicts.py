"""How a grasp benchmark reads the referee's verdicts: the first failing stage of a case, and
what a better ranking of the same particles could reach (the "ceilings")."""

from __future__ import annotations

import numpy as np


def first_failure(recognised: bool, found: bool, antipodal: bool, collision_free: bool, on_part: bool) -> str:
    """The first stage a benchmark case failed at ("" for a success), in pipeline order."""
    if not recognised:
        return "recognition"
    if not found:
        return "no grasp"
    if not antipodal:
        return "not antipodal"
    if not collision_free:
        return "collision"
    if not on_part:
        return "off part"
    return ""


def judged_widths(referee, widths) -> np.ndarray:
    """Openings as the referee takes them: within (0, max_opening]."""
    return np.clip(np.asarray(widths, np.float64), 1e-4, referee.gripper.max_opening)


def ceiling_verdicts(referee, det, case) -> dict:
    """Success of the heaviest particle that the referee finds geometrically sound, of the heaviest
    on the asked part, and of any particle; all False without a detection.

    ``referee`` has ``evaluate(poses, widths, target_object, part)`` and ``gripper``
    (:class:`~vimex_jax.sim.GraspEvaluator`); ``det`` a ``grasps`` dict {part: particles};
    ``case`` ``part_name`` and ``target_object`` (:class:`~vimex_jax.sim.BenchmarkCase`)."""
    out = dict(known_geometry=False, known_part=False, any_particle=False)
    g = det.grasps.get(case.part_name) if det is not None else None
    if g is None:
        return out
    finite = np.flatnonzero(np.isfinite(g.log_weight))
    if len(finite) == 0:
        return out
    order = finite[np.argsort(-g.log_weight[finite], kind="stable")]
    e = referee.evaluate(g.pose[order], judged_widths(referee, g.width[order]),
                         case.target_object, case.part_name)
    sound = e.antipodal & e.collision_free
    out["known_geometry"] = bool(sound.any() and e.success[np.argmax(sound)])
    out["known_part"] = bool(e.on_part.any() and e.success[np.argmax(e.on_part)])
    out["any_particle"] = bool(e.success.any())
    return out
