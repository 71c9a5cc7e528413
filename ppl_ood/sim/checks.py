"""The value checks of a scenario's environments: every key, type, range and size, and the plan.

:func:`validate_env` resolves one merged environment table (:mod:`ppl_ood.sim.scenarios` merges
the files and calls it; so does :meth:`~ppl_ood.sim.scenarios.EnvSpec.from_dict` for a config
read back from a data file). Every error is a :class:`ScenarioError` that names the file and the
key. Besides types and ranges, every size that the simulator turns into memory or work is
bounded here (the plan's extent, object sizes, texture cells, list lengths), and the places
where the car starts are checked against the walls:

- the plan (the walls' bounding box, after ``scale``) is at most :data:`MAX_PLAN` metres on a
  side (the collision grid of :class:`~ppl_ood.sim.geometry.Obstacles` grows with its area);
- with a closed wall polygon (``closed = true``, or a polyline that ends where it starts), every
  spawn rectangle (the default one, the bounding box, too) lies inside one such polygon: its four
  corners inside (or on) it and no edge of it crossing the rectangle; every object's position
  lies inside one. Without a closed polygon, the bounding box is the bound.
"""

from __future__ import annotations

import copy
import math
from typing import Any

from ppl_ood.sim.car import MIN_OBSTACLE_THICKNESS
from ppl_ood.sim.textures import MAX_CELLS, MIN_COLORS, TextureKind

#: The longest side of a plan, metres (after ``scale``; the built-ins reach 65 m).
MAX_PLAN = 100.0
#: The longest horizontal extent of one object, metres (``size[0]``, ``size[1]``).
MAX_OBJECT_SIZE = 20.0
#: The tallest object, metres (``size[2]``, ``height``).
MAX_HEIGHT = 10.0
#: The most shelf boards, and cone bands (a band is at least one texel of the cone's strip).
MAX_BOARDS = 32
MAX_BANDS = 64
#: The most walls, points of one wall, objects and spawn rectangles of one environment.
MAX_WALLS = 1000
MAX_POINTS = 1000
MAX_OBJECTS = 1000
MAX_SPAWN = 100


class ScenarioError(ValueError):
    """A scenario file that cannot be read or is invalid; the message names the file and key."""



ENV_KEYS = {
    "description": "free text",
    "wall_height": "height of walls and ceiling (m), default 1.0",
    "wall_thickness": "default wall thickness (m), default 0.1",
    "clearance": "free-pose clearance around the footprint (m), default 0.05, at most 0.3",
    "walls": "list of {points = [[x, y], ...], closed = false, thickness, texture = 'wall'}",
    "objects": "list of objects (see OBJECT_KEYS)",
    "textures": "table name -> texture spec; needs 'wall', 'floor'; 'ceiling' optional",
    "spawn": "list of [x0, y0, x1, y1] rectangles for free poses; default: the walls' bounds",
    "scale": "plan scale: wall points, object positions and spawn rectangles are multiplied by "
    "it (sizes, heights and textures are not), default 1.0, in [0.1, 10]",
}
"""Keys of a resolved environment."""
WALL_KEYS = {"points", "closed", "thickness", "texture"}
OBJECT_KEYS = {
    "box": {"size": None, "color": [150, 150, 150], "texture": ""},
    "cylinder": {"radius": None, "height": None, "color": [150, 150, 150], "texture": ""},
    "table": {"size": None, "leg": 0.05, "color": [140, 100, 60], "leg_color": [80, 60, 40]},
    "shelf": {"size": None, "boards": 3, "color": [120, 90, 60]},
    "cone": {
        "radius": 0.13,
        "height": 0.45,
        "bands": 5,
        "colors": [[255, 100, 0], [250, 250, 250]],
    },
}
"""Object kinds, their keys and defaults (None = required); all take ``kind`` and ``pose``."""
DEFAULT_CEILING = {"kind": "plain", "colors": [[225, 225, 220]]}
"""The ceiling's texture when an environment gives none."""
TEXTURE_DEFAULTS = {"scale": 1.0, "seed": 0, "cells": 2, "jitter": 0.0, "orientation": "vertical"}
TEXTURE_KEYS = {"kind", "colors", *TEXTURE_DEFAULTS}


def key_error(where: str, key: str, msg: str) -> ScenarioError:
    """The error of one key: ``FILE: key 'KEY': MESSAGE``."""
    return ScenarioError(f"{where}: key {key!r}: {msg}")


def _num(v: Any, where: str, key: str, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise key_error(where, key, f"expected a number, got {v!r}")
    if not math.isfinite(v):
        raise key_error(where, key, f"expected a finite number, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise key_error(where, key, f"value {v!r} is outside [{lo}, {hi}]")
    return float(v)


def _int(v: Any, where: str, key: str, lo: int = 0, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise key_error(where, key, f"expected an integer >= {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise key_error(where, key, f"value {v!r} is outside [{lo}, {hi}]")
    return int(v)


def _list(v: Any, where: str, key: str, most: int, what: str) -> list:
    """``v`` if it is a list of at most ``most`` entries (``what``: the message's noun)."""
    if not isinstance(v, list):
        raise key_error(where, key, f"expected a list of {what}, got {v!r}")
    if len(v) > most:
        raise key_error(where, key, f"{len(v)} {what}: at most {most} are allowed")
    return v


def _vec(v: Any, n: int | tuple[int, ...], where: str, key: str) -> list[float]:
    ns = (n,) if isinstance(n, int) else n
    if not isinstance(v, list) or len(v) not in ns:
        want = " or ".join(map(str, ns))
        raise key_error(where, key, f"expected a list of {want} numbers, got {v!r}")
    return [_num(x, where, f"{key}[{i}]") for i, x in enumerate(v)]


def _color(v: Any, where: str, key: str) -> list[int]:
    c = _vec(v, 3, where, key)
    if any(x < 0 or x > 255 for x in c):
        raise key_error(where, key, f"RGB components must be in 0..255, got {v!r}")
    return [int(round(x)) for x in c]


def check_keys(d: Any, allowed: set[str], where: str, key: str) -> dict:
    """Return ``d`` if it is a table of ``allowed`` keys only; else the error names the first."""
    if not isinstance(d, dict):
        raise key_error(where, key, f"expected a table, got {d!r}")
    bad = sorted(set(d) - allowed)
    if bad:
        raise key_error(
            where,
            f"{key}.{bad[0]}" if key else bad[0],
            f"unknown key; valid keys are: {', '.join(sorted(allowed))}",
        )
    return d


def validate_texture(t: Any, where: str, key: str) -> dict:
    """Validate a texture spec and fill its defaults (:data:`TEXTURE_DEFAULTS`).

    Args:
        t: The spec's table (``kind``, ``colors`` and optional keys).
        where: The file (for messages).
        key: The spec's key path (for messages), e.g. ``"env.train.textures.wall"``.

    Returns:
        The resolved spec (a new dict).

    Raises:
        ScenarioError: Naming the file and the offending key.
    """
    check_keys(t, TEXTURE_KEYS, where, key)
    if "kind" not in t:
        raise key_error(
            where, f"{key}.kind", "missing; one of " + ", ".join(k.value for k in TextureKind)
        )
    try:
        kind = TextureKind(t["kind"])
    except ValueError:
        raise key_error(
            where,
            f"{key}.kind",
            f"unknown kind {t['kind']!r}; valid kinds are: "
            + ", ".join(k.value for k in TextureKind),
        ) from None
    if not isinstance(t.get("colors"), list):
        raise key_error(where, f"{key}.colors", "missing or not a list of RGB triples")
    colors = [_color(c, where, f"{key}.colors[{i}]") for i, c in enumerate(t["colors"])]
    if len(colors) < MIN_COLORS[kind]:
        raise key_error(
            where, f"{key}.colors", f"kind {kind.value!r} needs >= {MIN_COLORS[kind]} colours"
        )
    out = {**TEXTURE_DEFAULTS, **t, "kind": kind.value, "colors": colors}
    out["scale"] = _num(out["scale"], where, f"{key}.scale", 0.05, 100.0)
    out["seed"] = _int(out["seed"], where, f"{key}.seed")
    out["cells"] = _int(out["cells"], where, f"{key}.cells", 1, MAX_CELLS)
    out["jitter"] = _num(out["jitter"], where, f"{key}.jitter", 0.0, 1.0)
    if out["orientation"] not in ("vertical", "horizontal"):
        raise key_error(where, f"{key}.orientation", "must be 'vertical' or 'horizontal'")
    return out


def validate_object(o: Any, where: str, key: str, textures: dict) -> dict:
    """Validate one object table (:data:`OBJECT_KEYS`) and fill its defaults (a new dict).

    Raises:
        ScenarioError: Naming the file and the offending key.
    """
    kinds = ", ".join(OBJECT_KEYS)
    if not isinstance(o, dict) or "kind" not in o:
        raise key_error(where, key, f"expected a table with a 'kind' ({kinds})")
    kind = o["kind"]
    if kind not in OBJECT_KEYS:
        raise key_error(where, f"{key}.kind", f"unknown kind {kind!r}; valid: {kinds}")
    spec = OBJECT_KEYS[kind]
    check_keys(o, {"kind", "pose", *spec}, where, key)
    if "pose" not in o:
        raise key_error(where, f"{key}.pose", "missing; give [x, y] or [x, y, yaw_degrees]")
    pose = _vec(o["pose"], (2, 3), where, f"{key}.pose")
    out: dict = {"kind": kind, "pose": pose + [0.0] * (3 - len(pose))}
    tmin = MIN_OBSTACLE_THICKNESS
    for k, default in spec.items():
        if k not in o and default is None:
            raise key_error(where, f"{key}.{k}", f"missing (required for kind {kind!r})")
        v = copy.deepcopy(o.get(k, default))
        kk = f"{key}.{k}"
        if k == "size":
            v = _vec(v, 3, where, kk)
            if min(v) < tmin:
                raise key_error(where, kk, f"every extent must be >= {tmin} m, got {v}")
            if max(v[:2]) > MAX_OBJECT_SIZE or v[2] > MAX_HEIGHT:
                raise key_error(
                    where, kk,
                    f"at most {MAX_OBJECT_SIZE} m across and {MAX_HEIGHT} m high, got {v}",
                )  # fmt: skip
        elif k in ("radius",):
            v = _num(v, where, kk, tmin / 2, 10.0)
        elif k in ("height", "leg"):
            v = _num(v, where, kk, tmin, MAX_HEIGHT)
        elif k in ("color", "leg_color"):
            v = _color(v, where, kk)
        elif k == "colors":
            if not isinstance(v, list) or len(v) < 2:
                raise key_error(where, kk, "expected a list of >= 2 RGB triples")
            v = [_color(c, where, f"{kk}[{i}]") for i, c in enumerate(v)]
        elif k in ("boards", "bands"):
            v = _int(v, where, kk, 1, MAX_BOARDS if k == "boards" else MAX_BANDS)
        elif k == "texture":
            if v and v not in textures:
                raise key_error(where, kk, f"unknown texture {v!r}; defined: {', '.join(textures)}")
        out[k] = v
    if kind == "table" and out["leg"] * 2 > min(out["size"][:2]):
        raise key_error(where, f"{key}.leg", "legs wider than half the table")
    return out


def validate_env(cfg: Any, where: str, key: str) -> dict:
    """Validate a merged environment table and fill defaults.

    Args:
        cfg: The merged table.
        where: The file (for messages).
        key: The table's key path (for messages), e.g. ``"env.train"``.

    Returns:
        The resolved config (a new dict).

    Raises:
        ScenarioError: Naming the file and the offending key.
    """
    check_keys(cfg, set(ENV_KEYS), where, key)
    out: dict = {"description": str(cfg.get("description", ""))}
    out["wall_height"] = _num(cfg.get("wall_height", 1.0), where, f"{key}.wall_height", 0.3, 10)
    wt = _num(
        cfg.get("wall_thickness", 0.1), where, f"{key}.wall_thickness", MIN_OBSTACLE_THICKNESS, 5
    )
    out["wall_thickness"] = wt
    out["clearance"] = _num(cfg.get("clearance", 0.05), where, f"{key}.clearance", 0.0, 0.3)
    # The plan scale is applied here and not stored: the resolved config holds metres, so
    # validating a resolved config again (EnvSpec.from_dict) does not scale it twice.
    sc = _num(cfg.get("scale", 1.0), where, f"{key}.scale", 0.1, 10.0)
    tex = cfg.get("textures", {})
    if not isinstance(tex, dict):
        raise key_error(where, f"{key}.textures", f"expected a table of texture specs, got {tex!r}")
    if "ceiling" not in tex:
        tex = {**tex, "ceiling": copy.deepcopy(DEFAULT_CEILING)}
    for need in ("wall", "floor"):
        if need not in tex:
            raise key_error(where, f"{key}.textures.{need}", "missing texture spec")
    out["textures"] = {n: validate_texture(t, where, f"{key}.textures.{n}") for n, t in tex.items()}
    walls = cfg.get("walls", [])
    if not isinstance(walls, list) or not walls:
        raise key_error(where, f"{key}.walls", "expected a non-empty list of wall tables")
    _list(walls, where, f"{key}.walls", MAX_WALLS, "walls")
    out["walls"] = []
    for i, w in enumerate(walls):
        kw = f"{key}.walls[{i}]"
        check_keys(w, WALL_KEYS, where, kw)
        pts = w.get("points")
        if not isinstance(pts, list) or len(pts) < 2:
            raise key_error(where, f"{kw}.points", "expected a list of >= 2 [x, y] points")
        _list(pts, where, f"{kw}.points", MAX_POINTS, "points")
        pts = [[sc * v for v in _vec(p, 2, where, f"{kw}.points[{j}]")] for j, p in enumerate(pts)]
        closed = w.get("closed", False)
        if not isinstance(closed, bool):
            raise key_error(where, f"{kw}.closed", f"expected true or false, got {closed!r}")
        th = _num(w.get("thickness", wt), where, f"{kw}.thickness", MIN_OBSTACLE_THICKNESS, 5)
        tx = w.get("texture", "wall")
        if tx not in out["textures"]:
            raise key_error(
                where,
                f"{kw}.texture",
                f"unknown texture {tx!r}; defined: " + ", ".join(out["textures"]),
            )
        out["walls"].append({"points": pts, "closed": closed, "thickness": th, "texture": tx})
    objs = cfg.get("objects", [])
    if not isinstance(objs, list):
        raise key_error(where, f"{key}.objects", "expected a list of object tables")
    _list(objs, where, f"{key}.objects", MAX_OBJECTS, "objects")
    out["objects"] = [
        validate_object(o, where, f"{key}.objects[{i}]", out["textures"])
        for i, o in enumerate(objs)
    ]
    for o in out["objects"]:
        o["pose"] = [sc * o["pose"][0], sc * o["pose"][1], o["pose"][2]]
    xs = [p[0] for w in out["walls"] for p in w["points"]]
    ys = [p[1] for w in out["walls"] for p in w["points"]]
    box = [min(xs), min(ys), max(xs), max(ys)]  # what the walls enclose at most
    if max(box[2] - box[0], box[3] - box[1]) > MAX_PLAN:
        raise key_error(
            where, f"{key}.walls",
            f"the plan spans {box[2] - box[0]:g} m by {box[3] - box[1]:g} m (after scale "
            f"{sc:g}); at most {MAX_PLAN:g} m on a side (the collision grid grows with its area)",
        )  # fmt: skip
    rooms = closed_polygons(out["walls"])
    for i, o in enumerate(out["objects"]):
        x, y = o["pose"][:2]
        if not (box[0] <= x <= box[2] and box[1] <= y <= box[3]):
            raise key_error(
                where, f"{key}.objects[{i}].pose",
                f"({x}, {y}) lies outside the walls (x in [{box[0]}, {box[2]}], y in "
                f"[{box[1]}, {box[3]}]); the camera would never see it",
            )  # fmt: skip
        if rooms and not any(point_in_polygon((x, y), poly) for poly in rooms):
            raise key_error(
                where, f"{key}.objects[{i}].pose",
                f"({x}, {y}) lies outside the walls' closed polygon(s) (inside their bounding "
                "box only); the camera would never see it",
            )  # fmt: skip
    spawn = cfg.get("spawn")
    if spawn is not None:
        if not isinstance(spawn, list) or not spawn:
            raise key_error(where, f"{key}.spawn", "expected a non-empty list of [x0, y0, x1, y1]")
        _list(spawn, where, f"{key}.spawn", MAX_SPAWN, "spawn rectangles")
        out["spawn"] = []
        for i, r in enumerate(spawn):
            r = [sc * v for v in _vec(r, 4, where, f"{key}.spawn[{i}]")]
            if r[2] <= r[0] or r[3] <= r[1]:
                raise key_error(where, f"{key}.spawn[{i}]", f"need x0 < x1 and y0 < y1, got {r}")
            if r[0] < box[0] or r[1] < box[1] or r[2] > box[2] or r[3] > box[3]:
                raise key_error(
                    where, f"{key}.spawn[{i}]",
                    f"{r} reaches outside the walls ({box}); the car would start outside "
                    "the room",
                )  # fmt: skip
            _check_spawn_in_rooms(r, rooms, where, f"{key}.spawn[{i}]")
            out["spawn"].append(r)
    else:
        _check_spawn_in_rooms(box, rooms, where, f"{key}.spawn", default=True)
        out["spawn"] = [box]
    return out


def _check_spawn_in_rooms(
    r: list[float], rooms: list[list[tuple[float, float]]], where: str, key: str,
    default: bool = False,
) -> None:  # fmt: skip
    """Refuse a spawn rectangle that no closed wall polygon holds (when there is one)."""
    if not rooms or any(rect_in_polygon(r, poly) for poly in rooms):
        return
    corners = [(r[0], r[1]), (r[2], r[1]), (r[2], r[3]), (r[0], r[3])]
    out = [c for c in corners if not any(point_in_polygon(c, p) for p in rooms)]
    why = (f"its corner ({out[0][0]:g}, {out[0][1]:g}) lies outside them" if out
           else "a wall of the polygon crosses it")  # fmt: skip
    what = (f"the default spawn area (the walls' bounding box {r})" if default
            else f"{r}")  # fmt: skip
    fix = ("give spawn = [[x0, y0, x1, y1], ...] rectangles inside the room" if default
           else "the car would start outside the room")  # fmt: skip
    raise key_error(
        where, key, f"{what} is not inside the walls' closed polygon(s): {why}; {fix}"
    )


# ----------------------------------------------------------------------------- plan geometry


def closed_polygons(walls: list[dict]) -> list[list[tuple[float, float]]]:
    """The closed wall polylines as polygons (lists of ``(x, y)``).

    A wall is closed with ``closed = true`` (>= 3 points), or when it ends where it starts (>= 4
    points; the repeated last point is dropped).
    """
    out = []
    for w in walls:
        pts = [(float(p[0]), float(p[1])) for p in w["points"]]
        if w["closed"] and len(pts) >= 3:
            out.append(pts)
        elif len(pts) >= 4 and pts[0] == pts[-1]:
            out.append(pts[:-1])
    return out


def _edges(poly: list[tuple[float, float]]):
    return zip(poly, poly[1:] + poly[:1])


def _on_segment(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> bool:
    cross = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
    scale = max(1.0, math.hypot(b[0] - a[0], b[1] - a[1]))
    return (
        abs(cross) <= 1e-9 * scale
        and min(a[0], b[0]) - 1e-9 <= p[0] <= max(a[0], b[0]) + 1e-9
        and min(a[1], b[1]) - 1e-9 <= p[1] <= max(a[1], b[1]) + 1e-9
    )


def point_in_polygon(p: tuple[float, float], poly: list[tuple[float, float]]) -> bool:
    """Whether ``p`` lies inside ``poly`` or on its boundary (even-odd rule)."""
    inside = False
    x, y = p
    for a, b in _edges(poly):
        if _on_segment(p, a, b):
            return True
        if (a[1] > y) != (b[1] > y):
            xc = a[0] + (y - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            if x < xc:
                inside = not inside
    return inside


def _crosses_open_rect(a: tuple[float, float], b: tuple[float, float], r: list[float]) -> bool:
    """Whether segment ``ab`` passes through the interior of rectangle ``r`` (Liang-Barsky)."""
    t0, t1 = 0.0, 1.0
    dx, dy = b[0] - a[0], b[1] - a[1]
    for p, q in ((-dx, a[0] - r[0]), (dx, r[2] - a[0]), (-dy, a[1] - r[1]), (dy, r[3] - a[1])):
        if p == 0:
            if q < 0:
                return False
            continue
        t = q / p
        if p < 0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
        if t0 > t1:
            return False
    # the clipped part lies in the closed rectangle; it enters the interior iff its midpoint does
    tm = 0.5 * (t0 + t1)
    mx, my = a[0] + tm * dx, a[1] + tm * dy
    return r[0] < mx < r[2] and r[1] < my < r[3]


def rect_in_polygon(r: list[float], poly: list[tuple[float, float]]) -> bool:
    """Whether rectangle ``[x0, y0, x1, y1]`` lies inside ``poly`` (its boundary may touch).

    Its four corners lie inside or on the polygon and no edge of the polygon crosses it.
    """
    corners = [(r[0], r[1]), (r[2], r[1]), (r[2], r[3]), (r[0], r[3])]
    if not all(point_in_polygon(c, poly) for c in corners):
        return False
    return not any(_crosses_open_rect(a, b, r) for a, b in _edges(poly))
