"""Obstacles for the IK: the object's outline (discs) and neighbouring fingers' links (capsules), and the
clearance of a finger's links from them (SI: m), from the joint points O, M1, M2, M3 of the paper.

The links are the segments O-M1, M1-M2 and M2-M3, optionally thickened to capsules of radius
``link_radius``. Gaps (m; negative = penetration):

- a link against a disc (centre c, radius r): ``dist(link, c) - r - link_radius``;
- a link against a capsule (segment a-b, radius r): ``dist(link, a-b) - r - link_radius``;
- the distal link M2-M3 against a disc its tip touches (``|M3 - c| <= r + link_radius + eps``): the tip is the
  contact, and the link's body stays out of the disc exactly while it comes in from outside, i.e. while M2
  lies on the outer side of the tangent at the contact. The gap is M2's height above that tangent,
  ``(M2 - M3) . (M3 - c) / |M3 - c|`` = ``l cos(angle between the link and the inward normal)``: positive
  from outside, 0 along the tangent, negative once the link's body cuts the disc (the plant's depth of
  the same link is then > 0: ``hil_sim.plant.collision``). A tip on the centre (no tangent): 0.

``clearance`` is the smallest gap (``inf`` without obstacles); a configuration is collision free when it is
``>= -eps`` (eps: the IK's length tolerance).
"""

# ruff: noqa: E741  (l is the paper's link length)

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["Capsule", "Disc", "Obstacles", "clearance", "clearance_batch", "link_gaps", "point_segment_distance",
           "segment_distance"]

hypot = math.hypot


@dataclass(frozen=True, slots=True)
class Disc:
    """A disc obstacle: centre (x, y) and radius r, m (finger base frame)."""

    x: float
    y: float
    r: float


@dataclass(frozen=True, slots=True)
class Capsule:
    """A capsule obstacle: the segment (ax, ay)-(bx, by) thickened by r, m (e.g. a neighbour's link)."""

    ax: float
    ay: float
    bx: float
    by: float
    r: float


@dataclass(frozen=True, slots=True)
class Obstacles:
    """What the IK must keep its links away from: discs, capsules, the clearance it prefers (``margin``, m)
    and the links' own radius (``link_radius``, m)."""

    discs: tuple[Disc, ...] = ()
    capsules: tuple[Capsule, ...] = ()
    margin: float = 0.0
    link_radius: float = 0.0

    def __post_init__(self) -> None:
        for i, d in enumerate(self.discs):
            if not (math.isfinite(d.x) and math.isfinite(d.y) and math.isfinite(d.r) and d.r >= 0.0):
                raise ValueError(f"obstacles: disc {i} needs a finite centre and a radius >= 0, got {d}")
        for i, c in enumerate(self.capsules):
            if not (all(math.isfinite(v) for v in (c.ax, c.ay, c.bx, c.by, c.r)) and c.r >= 0.0):
                raise ValueError(f"obstacles: capsule {i} needs finite end points and a radius >= 0, got {c}")
        if not (math.isfinite(self.margin) and self.margin >= 0.0):
            raise ValueError(f"obstacles: margin must be finite and >= 0 m, got {self.margin}")
        if not (math.isfinite(self.link_radius) and self.link_radius >= 0.0):
            raise ValueError(f"obstacles: link_radius must be finite and >= 0 m, got {self.link_radius}")

    def __bool__(self) -> bool:
        return bool(self.discs or self.capsules)

    @classmethod
    def of(cls, discs: Iterable[Sequence[float]] = (), capsules: Iterable[Sequence[float]] = (),
           margin: float = 0.0, link_radius: float = 0.0) -> Obstacles:
        """From plain numbers: discs as (x, y, r), capsules as (ax, ay, bx, by, r)."""
        ds = []
        for i, d in enumerate(discs):
            if len(d) != 3:
                raise ValueError(f"obstacles: disc {i} must be [x, y, r], got {list(d)!r}")
            ds.append(Disc(float(d[0]), float(d[1]), float(d[2])))
        cs = []
        for i, c in enumerate(capsules):
            if len(c) != 5:
                raise ValueError(f"obstacles: capsule {i} must be [ax, ay, bx, by, r], got {list(c)!r}")
            cs.append(Capsule(float(c[0]), float(c[1]), float(c[2]), float(c[3]), float(c[4])))
        return cls(tuple(ds), tuple(cs), float(margin), float(link_radius))


def point_segment_distance(px: float, py: float, ax: float, ay: float, bx: float, by: float) -> float:
    """Distance (m) from the point P to the segment A-B."""
    dx, dy = bx - ax, by - ay
    den = dx * dx + dy * dy
    t = 0.0 if den == 0.0 else ((px - ax) * dx + (py - ay) * dy) / den
    t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
    return hypot(ax + t * dx - px, ay + t * dy - py)


def _cross(ax: float, ay: float, bx: float, by: float) -> float:
    return ax * by - ay * bx


def segment_distance(ax: float, ay: float, bx: float, by: float,
                     cx: float, cy: float, dx: float, dy: float) -> float:
    """Distance (m) between the segments A-B and C-D (0 when they cross)."""
    r1 = _cross(bx - ax, by - ay, cx - ax, cy - ay)
    r2 = _cross(bx - ax, by - ay, dx - ax, dy - ay)
    r3 = _cross(dx - cx, dy - cy, ax - cx, ay - cy)
    r4 = _cross(dx - cx, dy - cy, bx - cx, by - cy)
    if ((r1 > 0.0 and r2 < 0.0) or (r1 < 0.0 and r2 > 0.0)) and ((r3 > 0.0 and r4 < 0.0) or (r3 < 0.0 and r4 > 0.0)):
        return 0.0  # a proper crossing
    return min(point_segment_distance(ax, ay, cx, cy, dx, dy), point_segment_distance(bx, by, cx, cy, dx, dy),
               point_segment_distance(cx, cy, ax, ay, bx, by), point_segment_distance(dx, dy, ax, ay, bx, by))


def link_gaps(pts: Sequence[float], obs: Obstacles, eps: float = 0.0) -> tuple[float, float, float]:
    """Per link (1, 2, 3) the smallest gap (m) to the obstacles (module doc); ``inf`` when none counts.

    ``pts`` = (x1, y1, x2, y2, x3, y3): M1, M2, M3 in the finger base frame (O at the origin).
    """
    x1, y1, x2, y2, x3, y3 = pts
    segs = ((0.0, 0.0, x1, y1), (x1, y1, x2, y2), (x2, y2, x3, y3))
    rl = obs.link_radius
    out = [math.inf, math.inf, math.inf]
    for k, (ax, ay, bx, by) in enumerate(segs):
        g = math.inf
        for d in obs.discs:
            dist = point_segment_distance(d.x, d.y, ax, ay, bx, by)
            if k == 2:
                tip_c = hypot(x3 - d.x, y3 - d.y)
                if tip_c <= d.r + rl + eps:  # the tip touches this disc: M2's height above the tangent
                    h = 0.0 if tip_c == 0.0 else ((x2 - x3) * (x3 - d.x) + (y2 - y3) * (y3 - d.y)) / tip_c
                    g = min(g, h)
                    continue
            g = min(g, dist - d.r - rl)
        for c in obs.capsules:
            g = min(g, segment_distance(ax, ay, bx, by, c.ax, c.ay, c.bx, c.by) - c.r - rl)
        out[k] = g
    return out[0], out[1], out[2]


def clearance(q: Sequence[float], l: float, obs: Obstacles, eps: float = 0.0) -> float:
    """The smallest gap (m) of the finger at ``q`` (rad) with links of ``l`` (m) to ``obs``; inf if none."""
    a1 = float(q[0])
    a2 = a1 + float(q[1])
    a3 = a2 + float(q[2])
    x1, y1 = l * math.sin(a1), l * math.cos(a1)
    x2, y2 = x1 + l * math.sin(a2), y1 + l * math.cos(a2)
    return min(link_gaps((x1, y1, x2, y2, x2 + l * math.sin(a3), y2 + l * math.cos(a3)), obs, eps))


Arr = npt.NDArray[np.float64]


def _pseg_vec(px: Arr | float, py: Arr | float, ax: Arr | float, ay: Arr | float, bx: Arr | float,
              by: Arr | float) -> Arr:
    """:func:`point_segment_distance`, element-wise (broadcast)."""
    dx = np.subtract(bx, ax)
    dy = np.subtract(by, ay)
    den = dx * dx + dy * dy
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(den > 0.0, (np.subtract(px, ax) * dx + np.subtract(py, ay) * dy) / den, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.asarray(np.hypot(ax + t * dx - px, ay + t * dy - py))


def _seg_seg_vec(ax: Arr, ay: Arr, bx: Arr, by: Arr, c: Capsule) -> Arr:
    ex, ey = bx - ax, by - ay
    fx, fy = c.bx - c.ax, c.by - c.ay
    r1 = ex * (c.ay - ay) - ey * (c.ax - ax)
    r2 = ex * (c.by - ay) - ey * (c.bx - ax)
    r3 = fx * (ay - c.ay) - fy * (ax - c.ax)
    r4 = fx * (by - c.ay) - fy * (bx - c.ax)
    cross = (r1 * r2 < 0.0) & (r3 * r4 < 0.0)
    d = np.minimum(np.minimum(_pseg_vec(c.ax, c.ay, ax, ay, bx, by), _pseg_vec(c.bx, c.by, ax, ay, bx, by)),
                   np.minimum(_pseg_vec(ax, ay, c.ax, c.ay, c.bx, c.by), _pseg_vec(bx, by, c.ax, c.ay, c.bx, c.by)))
    return np.asarray(np.where(cross, 0.0, d))


def clearance_batch(t1: npt.NDArray[np.float64], t2: npt.NDArray[np.float64], t3: npt.NDArray[np.float64],
                    l: float, obs: Obstacles, eps: float = 0.0) -> npt.NDArray[np.float64]:
    """:func:`clearance` of many configurations (arrays of the same shape, rad), vectorised."""
    a2 = t1 + t2
    a3 = a2 + t3
    x1, y1 = l * np.sin(t1), l * np.cos(t1)
    x2, y2 = x1 + l * np.sin(a2), y1 + l * np.cos(a2)
    x3, y3 = x2 + l * np.sin(a3), y2 + l * np.cos(a3)
    zero = np.zeros_like(x1)
    segs = ((zero, zero, x1, y1), (x1, y1, x2, y2), (x2, y2, x3, y3))
    rl = obs.link_radius
    g = np.full_like(x1, math.inf)
    for k, (ax, ay, bx, by) in enumerate(segs):
        for d in obs.discs:
            dist = _pseg_vec(d.x, d.y, ax, ay, bx, by)
            if k == 2:
                tip_c = np.hypot(x3 - d.x, y3 - d.y)
                touch = tip_c <= d.r + rl + eps
                with np.errstate(invalid="ignore", divide="ignore"):
                    h = np.where(tip_c > 0.0, ((x2 - x3) * (x3 - d.x) + (y2 - y3) * (y3 - d.y)) / tip_c, 0.0)
                gap = np.where(touch, h, dist - d.r - rl)
            else:
                gap = dist - d.r - rl
            g = np.minimum(g, gap)
        for c in obs.capsules:
            g = np.minimum(g, _seg_seg_vec(ax, ay, bx, by, c) - c.r - rl)
    return g
