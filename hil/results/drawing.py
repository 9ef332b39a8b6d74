"""The mechanism in 2D, for the viewer and the plots: what moves and what does not. Pure.

:func:`drawing` splits a mechanism's ``polylines(q)`` into links, joints, the fixed frame and
pivots, and the tool (the excavator's bucket and tip); coordinates in the world frame (m, y up).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from plant_emulator.mechanisms.base import FloatArray, Mechanism

__all__ = ["Drawing", "bounds", "drawing", "tip"]

#: the tip ``T`` among the vertices of the excavator's bucket outline (``D``, the back of the
#: shell from the lug ``F`` to ``T``, ``D`` again: see ``Excavator.polylines``)
_BUCKET_TIP = 9


@dataclass(frozen=True)
class Drawing:
    """One instant of a mechanism for a 2D view: world frame, y up, m.

    ``links`` (line strips) and ``joints`` (points, shape (k, 2)) move; ``tool`` is the tool's
    outline (the excavator's bucket) and ``tip`` its tip (shape (2,)); ``frame`` (line strips)
    and ``ground`` (points) do not move.
    """

    links: list[FloatArray]
    joints: FloatArray
    frame: list[FloatArray] = field(default_factory=list)
    ground: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    tool: list[FloatArray] = field(default_factory=list)
    tip: FloatArray | None = None


def drawing(mech: Mechanism, q: FloatArray) -> Drawing:
    """Split ``mech.polylines(q)`` into what moves and what does not (see :class:`Drawing`)."""
    from plant_emulator.mechanisms import Excavator, Gymnast

    lines = [np.asarray(p, dtype=float) for p in mech.polylines(q)]
    if isinstance(mech, Excavator):
        # the linkage is solved once, by polylines: its strips hold the joints (frame; O1 B;
        # B C D; O4 P; P C; O6 E; E F; bucket), the same numbers as mech.joints(q) and the tip
        # as mech.tip_pose(q)
        o1_b, b_c_d, o4_p, _, o6_e, e_f = lines[1:7]
        return Drawing(
            links=lines[1:7],
            joints=np.array([o1_b[1], b_c_d[1], o4_p[1], b_c_d[2], o6_e[1], e_f[1]]),
            frame=lines[:1],
            ground=np.array([o1_b[0], o4_p[0], o6_e[0]]),
            tool=lines[7:],
            tip=lines[7][_BUCKET_TIP].copy(),
        )
    if isinstance(mech, Gymnast):
        pts = lines[0]  # the body's strip: bar, three joints, toe (mech.joints(q))
        return Drawing(
            links=lines[:1], joints=pts[1:], frame=lines[1:], ground=pts[:1], tip=pts[-1]
        )
    ends = np.array([p[i] for p in lines for i in (0, -1)]) if lines else np.zeros((0, 2))
    return Drawing(links=lines, joints=ends, ground=np.zeros((1, 2)))


def tip(mech: Mechanism, q: FloatArray) -> FloatArray | None:
    """The tool tip (m, shape (2,)) of :func:`drawing`, without the rest of the drawing."""
    from plant_emulator.mechanisms import Excavator, Gymnast

    if isinstance(mech, Excavator):
        return np.asarray(mech.tip_pose(q), dtype=float)[:2]
    if isinstance(mech, Gymnast):
        return np.asarray(mech.joints(q), dtype=float)[-1]
    return None


def bounds(mech: Mechanism, q0: FloatArray) -> tuple[tuple[float, float], tuple[float, float]]:
    """x and y range (m) that holds the mechanism's motion around ``q0`` (generous)."""
    from plant_emulator.mechanisms import Gymnast

    if isinstance(mech, Gymnast):
        r = 1.1 * float(np.sum(mech.l))
        return (-r, r), (-r, r)
    d = drawing(mech, q0)
    pts = np.vstack([*d.links, *d.frame, *d.tool, d.joints, d.ground])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    c, half = 0.5 * (lo + hi), 0.5 * float(np.max(hi - lo)) * 1.5 + 0.05
    return (c[0] - half, c[0] + half), (c[1] - half, c[1] + half)
