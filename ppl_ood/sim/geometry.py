r"""2-D collision geometry: oriented boxes and circles, exact distances and a distance grid.

The scene's obstacles are known declaratively, so collisions are decided in the floor plane,
analytically and vectorised over all substep poses of a motion at once (no pybullet queries).
The car's footprint is a union of discs (:mod:`ppl_ood.sim.car`), so a pose collides iff some
disc centre lies closer than the disc radius to an obstacle:
:math:`\min_i d_i(c) < r`, where :math:`d_i` is the signed distance to obstacle :math:`i`.

For speed, :class:`Obstacles` precomputes the truncated signed distance
:math:`D(g) = \min(T, \min_i d_i(g))` on a grid of spacing :math:`h`. The signed distance of a
union of convex sets is 1-Lipschitz, so at a point :math:`c` whose nearest grid node is
:math:`g`: :math:`|d(c) - D(g)| \le h / \sqrt{2}` (when :math:`D(g) < T`). Points whose grid
value is more than :math:`h/\sqrt 2` from the threshold are decided by the grid; the few others
(and points off the grid) get the exact distance. The answer is therefore exact, not approximate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_GRID_NODES = 100_000_000
"""The most nodes of a distance grid (400 MB of float32; a 100 m plan at 2 cm needs about 26
million, the largest built-in about 9 million)."""


@dataclass(frozen=True)
class Box2D:
    """An oriented rectangle: centre, yaw (rad) and half extents (m)."""

    cx: float
    cy: float
    yaw: float
    hx: float
    hy: float


@dataclass(frozen=True)
class Circle2D:
    """A disc: centre and radius (m)."""

    cx: float
    cy: float
    r: float


def _box_sdf(px: np.ndarray, py: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Signed distance from points to boxes.

    Args:
        px: Point x coordinates, shape (N,).
        py: Point y coordinates, shape (N,).
        boxes: (M, 6) rows ``(cx, cy, cos, sin, hx, hy)``.

    Returns:
        (N, M) signed distances (negative inside).
    """
    dx = px[:, None] - boxes[None, :, 0]
    dy = py[:, None] - boxes[None, :, 1]
    c, s = boxes[None, :, 2], boxes[None, :, 3]
    qx = np.abs(c * dx + s * dy) - boxes[None, :, 4]
    qy = np.abs(-s * dx + c * dy) - boxes[None, :, 5]
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    inside = np.minimum(np.maximum(qx, qy), 0.0)
    return outside + inside


def _circle_sdf(px: np.ndarray, py: np.ndarray, circles: np.ndarray) -> np.ndarray:
    """Signed distance from points (N,) to circles (M, 3) -> (N, M)."""
    return (
        np.hypot(px[:, None] - circles[None, :, 0], py[:, None] - circles[None, :, 1])
        - circles[None, :, 2]
    )


class Obstacles:
    """The static obstacles of one environment, with exact and grid-accelerated distances.

    Args:
        boxes: Oriented rectangles.
        circles: Discs.
        resolution: Grid spacing :math:`h` (m).
        truncation: Distances are stored up to :math:`T` (m); must exceed every radius queried.

    The grid covers the obstacles' bounding box grown by ``truncation``: every point outside it
    is at least ``truncation`` from all obstacles, so lookups clamp to the border (whose nodes
    hold ``truncation``) and need no range test.
    """

    def __init__(
        self,
        boxes: list[Box2D],
        circles: list[Circle2D],
        resolution: float = 0.02,
        truncation: float = 0.5,
    ) -> None:
        self.boxes = np.array(
            [[b.cx, b.cy, math.cos(b.yaw), math.sin(b.yaw), b.hx, b.hy] for b in boxes],
            dtype=np.float64,
        ).reshape(-1, 6)  # (Mb, 6)
        self.circles = np.array([[c.cx, c.cy, c.r] for c in circles], dtype=np.float64).reshape(
            -1, 3
        )  # (Mc, 3)
        self.h = float(resolution)
        self.truncation = float(truncation)
        lo, hi = self.aabbs()
        if len(lo):
            bounds = (
                float(lo[:, 0].min() - truncation),
                float(lo[:, 1].min() - truncation),
                float(hi[:, 0].max() + truncation),
                float(hi[:, 1].max() + truncation),
            )
        else:
            bounds = (-1.0, -1.0, 1.0, 1.0)
        self.bounds = bounds
        if truncation <= 2 * resolution:
            raise ValueError(f"truncation: must exceed 2 * resolution, got {truncation}")
        self._build_grid(lo, hi)

    def aabbs(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of every obstacle, boxes first: two (M, 2) arrays (lo, hi)."""
        b = self.boxes
        ex = np.abs(b[:, 2]) * b[:, 4] + np.abs(b[:, 3]) * b[:, 5]
        ey = np.abs(b[:, 3]) * b[:, 4] + np.abs(b[:, 2]) * b[:, 5]
        c = self.circles
        lo = np.concatenate([np.stack([b[:, 0] - ex, b[:, 1] - ey], 1), c[:, :2] - c[:, 2:]])
        hi = np.concatenate([np.stack([b[:, 0] + ex, b[:, 1] + ey], 1), c[:, :2] + c[:, 2:]])
        return lo, hi

    def _build_grid(self, lo: np.ndarray, hi: np.ndarray) -> None:
        x0, y0, x1, y1 = self.bounds
        h, t = self.h, self.truncation
        self.nx = int(math.ceil((x1 - x0) / h)) + 1
        self.ny = int(math.ceil((y1 - y0) / h)) + 1
        if self.nx * self.ny > MAX_GRID_NODES:  # checked before the grid is allocated
            raise ValueError(
                f"obstacles: a distance grid of {self.nx} x {self.ny} nodes (spacing {h} m over "
                f"{x1 - x0:g} m x {y1 - y0:g} m) is more than {MAX_GRID_NODES:,}; use a smaller "
                "plan or a coarser resolution"
            )
        grid = np.full((self.ny, self.nx), t, dtype=np.float32)  # (ny, nx), row = y
        nb = len(self.boxes)
        for i in range(len(lo)):
            # Only nodes within T of the obstacle can have a distance below T.
            ia = max(0, int(math.floor((lo[i, 0] - t - x0) / h)))
            ib = min(self.nx, int(math.ceil((hi[i, 0] + t - x0) / h)) + 1)
            ja = max(0, int(math.floor((lo[i, 1] - t - y0) / h)))
            jb = min(self.ny, int(math.ceil((hi[i, 1] + t - y0) / h)) + 1)
            if ia >= ib or ja >= jb:
                continue
            gx = x0 + h * np.arange(ia, ib)
            gy = y0 + h * np.arange(ja, jb)
            px, py = np.meshgrid(gx, gy)  # (nj, ni)
            px, py = px.ravel(), py.ravel()
            if i < nb:
                d = _box_sdf(px, py, self.boxes[i : i + 1])[:, 0]
            else:
                d = _circle_sdf(px, py, self.circles[i - nb : i - nb + 1])[:, 0]
            win = grid[ja:jb, ia:ib]
            np.minimum(win, d.reshape(win.shape).astype(np.float32), out=win)
        self.grid = grid
        self._flat = grid.reshape(-1)
        self._origin = np.array([x0, y0])
        self._inv_h = 1.0 / h
        self._max_ij = np.array([self.nx - 1, self.ny - 1])
        # Lipschitz slack of the nearest-node lookup, plus float32 rounding.
        self.slack = h / math.sqrt(2.0) + 1e-5

    def exact_distance(self, points: np.ndarray) -> np.ndarray:
        """Exact signed distance to the nearest obstacle.

        Args:
            points: (N, 2).

        Returns:
            (N,) signed distance (negative inside an obstacle; +inf with no obstacles).
        """
        px, py = points[:, 0], points[:, 1]
        d = np.full(len(points), np.inf)
        if len(self.boxes):
            d = np.minimum(d, _box_sdf(px, py, self.boxes).min(axis=1))
        if len(self.circles):
            d = np.minimum(d, _circle_sdf(px, py, self.circles).min(axis=1))
        return d

    def nearest(self, point: np.ndarray) -> int:
        """Index of the obstacle nearest to one point (boxes first, then circles), or -1.

        Args:
            point: (2,).

        Returns:
            The index into ``boxes`` then ``circles`` (the order of the constructor's lists).
        """
        px, py = np.asarray(point, dtype=np.float64).reshape(1, 2).T
        d = np.concatenate(
            [
                _box_sdf(px, py, self.boxes)[0] if len(self.boxes) else np.zeros(0),
                _circle_sdf(px, py, self.circles)[0] if len(self.circles) else np.zeros(0),
            ]
        )
        return int(np.argmin(d)) if len(d) else -1

    def grid_distance(self, points: np.ndarray) -> np.ndarray:
        """Grid value at each point's nearest node (clamped to the grid).

        Args:
            points: (N, 2).

        Returns:
            (N,) float32 values, within ``slack`` of the truncated signed distance.
        """
        ij = np.rint((points - self._origin) * self._inv_h).astype(np.intp)  # (N, 2)
        np.maximum(ij, 0, out=ij)
        np.minimum(ij, self._max_ij, out=ij)
        return self._flat[ij[:, 1] * self.nx + ij[:, 0]]

    def within(self, points: np.ndarray, radius: float) -> np.ndarray:
        """Whether each point is closer than ``radius`` to an obstacle (exact answer).

        Args:
            points: (N, 2).
            radius: Threshold (m); must be below ``truncation - slack``.

        Returns:
            (N,) bool: signed distance < radius.
        """
        if radius >= self.truncation - self.slack:
            raise ValueError(
                f"radius: {radius} m is too large for the distance grid (truncation "
                f"{self.truncation} m); use a smaller radius or a larger truncation"
            )
        vals = self.grid_distance(points)
        hit = vals < radius - self.slack
        unsure = np.abs(vals - radius) <= self.slack
        if unsure.any():
            idx = np.flatnonzero(unsure)
            hit[idx] = self.exact_distance(points[idx]) < radius
        return hit

    def surely_beyond(self, points: np.ndarray, radius: float) -> np.ndarray:
        """Points certainly farther than ``radius`` from every obstacle (grid only).

        ``True`` guarantees distance >= radius; points within the grid's slack of ``radius``
        count as not beyond (no exact fallback).

        Args:
            points: (N, 2).
            radius: Threshold (m); must be below ``truncation - slack``.

        Returns:
            (N,) bool.
        """
        if radius >= self.truncation - self.slack:
            raise ValueError(f"radius: {radius} m is too large for the distance grid")
        return self.grid_distance(points) >= radius + self.slack

    def first_within(self, points: np.ndarray, radius: float) -> int:
        """Index of the first point closer than ``radius`` to an obstacle (exact), or -1.

        Cheaper than :meth:`within` for a motion: only the undecided points before the first
        certain hit are resolved exactly.

        Args:
            points: (N, 2), in time order.
            radius: Threshold (m); must be below ``truncation - slack``.

        Returns:
            The index, or -1 when no point is within ``radius``.
        """
        if radius >= self.truncation - self.slack:
            raise ValueError(f"radius: {radius} m is too large for the distance grid")
        vals = self.grid_distance(points)
        cand = vals <= radius + self.slack  # certain or undecided hits
        i0 = int(cand.argmax())
        if not cand[i0]:
            return -1
        sure = vals[i0:] < radius - self.slack
        j = int(sure.argmax())
        stop = i0 + j if sure[j] else len(points)
        if stop == i0:
            return i0
        idx = i0 + np.flatnonzero(cand[i0:stop])  # undecided points before the first sure hit
        hit = self.exact_distance(points[idx]) < radius
        k = int(hit.argmax())
        if hit[k]:
            return int(idx[k])
        return stop if stop < len(points) else -1
