"""Scenarios and environments as declarative TOML data (docs/data.md, "Scenarios").

A scenario file (the built-ins live in ``ppl_ood/sim/scenarios/*.toml``) looks like::

    [scenario]
    name = "mine"
    description = "What the scenario tests."

    [base]                      # what every environment starts from (optional)
    wall_height = 1.0           # metres; also the ceiling's height
    walls = [
      { points = [[0, 0], [12, 0], [12, 9], [0, 9]], closed = true },  # outer walls
      { points = [[6, 0], [6, 5]], thickness = 0.2 },                    # a partition
    ]
    objects = [
      { kind = "table", pose = [3, 3, 30], size = [1.2, 0.8, 0.75] },   # pose = x, y, yaw (deg)
      { kind = "box", pose = [9, 6], size = [0.6, 0.6, 0.5], color = [150, 110, 60] },
    ]
    [base.textures]
    wall = { kind = "bricks", colors = [[150, 60, 40], [220, 210, 200]], cells = 4, scale = 0.6 }
    floor = { kind = "checkers", colors = [[90, 90, 90], [160, 160, 160]], scale = 1.0 }

    [env.train]                 # an environment: the base, deep-merged with this table
    [env.test]
    inherit = "train"           # optional: start from another environment instead of the base
    textures.wall = { kind = "stripes", colors = [[20, 90, 200], [240, 240, 240]], cells = 4 }
    add_objects = [{ kind = "cone", pose = [4, 6] }]   # appended to the inherited objects

Environment keys (:data:`ENV_KEYS`): ``walls`` (polylines of wall segments, each a box of
``thickness`` around the segment; ``closed`` joins the last point to the first; ``texture`` names
an entry of ``textures``), ``objects`` (kinds and keys in :data:`OBJECT_KEYS`: ``box``,
``cylinder``, ``table``, ``shelf``, ``cone``; see :mod:`ppl_ood.sim.layout`), ``textures``
(name -> texture spec, see :mod:`ppl_ood.sim.textures`; ``wall`` and ``floor`` are required,
``ceiling`` defaults to plain light grey; more names can be used by walls and boxes),
``spawn`` (rectangles ``[x0, y0, x1, y1]`` where fresh poses are drawn; default: the walls'
bounding box, so give it when that box is not all inside the building), ``scale`` (the plan's
scale: wall points, object positions and spawn rectangles are multiplied by it; sizes, heights
and textures are not), ``clearance``,
``wall_height``, ``wall_thickness``, ``description``. Lengths are metres, colours RGB 0-255.

Merging: tables merge key by key (recursively); any other value, lists included, replaces the
inherited one; ``add_walls`` / ``add_objects`` append. The resolved environment is validated
(unknown keys, types, ranges) and every error names the file and the key. See :data:`ENV_KEYS`,
:data:`OBJECT_KEYS` and :mod:`ppl_ood.sim.textures` for the keys.

User scenarios: every ``*.toml`` in the directories of the environment variable
``PPL_OOD_SCENARIOS`` (``os.pathsep``-separated) and in ``extra_dirs``. A scenario name may be
defined only once (a user file may not shadow a built-in).
"""

from __future__ import annotations

import copy
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ppl_ood.config import unknown_name
from ppl_ood.sim.car import MIN_OBSTACLE_THICKNESS
from ppl_ood.sim.textures import MIN_COLORS, TextureKind

BUILTIN_DIR = Path(__file__).resolve().parent / "scenarios"
ENV_VAR = "PPL_OOD_SCENARIOS"
CONFIG_VERSION = 1
"""Version of the resolved environment config (bump when its meaning changes)."""


class ScenarioError(ValueError):
    """A scenario file that cannot be read or is invalid; the message names the file and key."""


@dataclass(frozen=True)
class EnvSpec:
    """One fully resolved environment of a scenario.

    Attributes:
        scenario: Scenario name.
        name: Environment name.
        index: Position of the environment in its scenario's sorted list of names.
        config_json: The resolved config (see :meth:`to_dict`) as canonical JSON.
        source: The TOML file it came from (informational; not part of :meth:`to_dict`).
    """

    scenario: str
    name: str
    index: int
    config_json: str
    source: str = field(default="", compare=False)

    @property
    def config(self) -> dict:
        """A fresh copy of the resolved config dict."""
        return json.loads(self.config_json)

    def to_dict(self) -> dict:
        """JSON-able dict: scenario, name, index, config_version and the resolved config."""
        return {
            "scenario": self.scenario,
            "name": self.name,
            "index": self.index,
            "config_version": CONFIG_VERSION,
            "config": self.config,
        }

    def scaled(self, scale: float) -> EnvSpec:
        """This environment with its plan drawn ``scale`` times larger (the ``scale`` key).

        Wall points, object positions and spawn rectangles are multiplied; sizes, heights and
        textures are kept (how the scale of a built-in scenario was chosen, docs/data.md). The
        same code as a file's ``scale`` key: the config is validated again with it.
        """
        d = self.to_dict()
        d["config"]["scale"] = scale
        return EnvSpec.from_dict(d)

    @classmethod
    def from_dict(cls, d: dict) -> EnvSpec:
        """Rebuild a spec from :meth:`to_dict` output (for example from HDF5 attributes).

        Args:
            d: ``{"scenario", "name", "index", "config", "config_version"}``; the config is
                validated again (so a hand-written config gets its defaults).

        Returns:
            The :class:`EnvSpec`.

        Raises:
            ScenarioError: If the dict is not a valid resolved spec.
        """
        where = "<EnvSpec dict>"
        for k in ("scenario", "name", "index", "config"):
            if k not in d:
                raise ScenarioError(f"{where}: missing key {k!r}")
        if d.get("config_version", CONFIG_VERSION) != CONFIG_VERSION:
            raise ScenarioError(
                f"{where}: config_version {d['config_version']!r} is not supported "
                f"(this version reads {CONFIG_VERSION})"
            )
        cfg = validate_env(copy.deepcopy(d["config"]), where, f"env.{d['name']}")
        return cls(d["scenario"], d["name"], int(d["index"]), _canon(cfg))


def _canon(cfg: dict) -> str:
    return json.dumps(cfg, sort_keys=True, separators=(",", ":"))


# ----------------------------------------------------------------------------- validation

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
MERGE_KEYS = {"inherit", "add_walls", "add_objects"}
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


def _err(where: str, key: str, msg: str) -> ScenarioError:
    return ScenarioError(f"{where}: key {key!r}: {msg}")


def _num(v: Any, where: str, key: str, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _err(where, key, f"expected a number, got {v!r}")
    if not math.isfinite(v):
        raise _err(where, key, f"expected a finite number, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise _err(where, key, f"value {v!r} is outside [{lo}, {hi}]")
    return float(v)


def _int(v: Any, where: str, key: str, lo: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise _err(where, key, f"expected an integer >= {lo}, got {v!r}")
    return int(v)


def _vec(v: Any, n: int | tuple[int, ...], where: str, key: str) -> list[float]:
    ns = (n,) if isinstance(n, int) else n
    if not isinstance(v, list) or len(v) not in ns:
        raise _err(where, key, f"expected a list of {' or '.join(map(str, ns))} numbers, got {v!r}")
    return [_num(x, where, f"{key}[{i}]") for i, x in enumerate(v)]


def _color(v: Any, where: str, key: str) -> list[int]:
    c = _vec(v, 3, where, key)
    if any(x < 0 or x > 255 for x in c):
        raise _err(where, key, f"RGB components must be in 0..255, got {v!r}")
    return [int(round(x)) for x in c]


def _keys(d: Any, allowed: set[str], where: str, key: str) -> dict:
    if not isinstance(d, dict):
        raise _err(where, key, f"expected a table, got {d!r}")
    bad = sorted(set(d) - allowed)
    if bad:
        raise _err(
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
    _keys(t, TEXTURE_KEYS, where, key)
    if "kind" not in t:
        raise _err(
            where, f"{key}.kind", "missing; one of " + ", ".join(k.value for k in TextureKind)
        )
    try:
        kind = TextureKind(t["kind"])
    except ValueError:
        raise _err(
            where,
            f"{key}.kind",
            f"unknown kind {t['kind']!r}; valid kinds are: "
            + ", ".join(k.value for k in TextureKind),
        ) from None
    if not isinstance(t.get("colors"), list):
        raise _err(where, f"{key}.colors", "missing or not a list of RGB triples")
    colors = [_color(c, where, f"{key}.colors[{i}]") for i, c in enumerate(t["colors"])]
    if len(colors) < MIN_COLORS[kind]:
        raise _err(
            where, f"{key}.colors", f"kind {kind.value!r} needs >= {MIN_COLORS[kind]} colours"
        )
    out = {**TEXTURE_DEFAULTS, **t, "kind": kind.value, "colors": colors}
    out["scale"] = _num(out["scale"], where, f"{key}.scale", 0.05, 100.0)
    out["seed"] = _int(out["seed"], where, f"{key}.seed")
    out["cells"] = _int(out["cells"], where, f"{key}.cells", 1)
    out["jitter"] = _num(out["jitter"], where, f"{key}.jitter", 0.0, 1.0)
    if out["orientation"] not in ("vertical", "horizontal"):
        raise _err(where, f"{key}.orientation", "must be 'vertical' or 'horizontal'")
    return out


def _validate_object(o: Any, where: str, key: str, textures: dict) -> dict:
    if not isinstance(o, dict) or "kind" not in o:
        raise _err(where, key, f"expected a table with a 'kind' ({', '.join(OBJECT_KEYS)})")
    kind = o["kind"]
    if kind not in OBJECT_KEYS:
        raise _err(where, f"{key}.kind", f"unknown kind {kind!r}; valid: {', '.join(OBJECT_KEYS)}")
    spec = OBJECT_KEYS[kind]
    _keys(o, {"kind", "pose", *spec}, where, key)
    if "pose" not in o:
        raise _err(where, f"{key}.pose", "missing; give [x, y] or [x, y, yaw_degrees]")
    pose = _vec(o["pose"], (2, 3), where, f"{key}.pose")
    out: dict = {"kind": kind, "pose": pose + [0.0] * (3 - len(pose))}
    tmin = MIN_OBSTACLE_THICKNESS
    for k, default in spec.items():
        if k not in o and default is None:
            raise _err(where, f"{key}.{k}", f"missing (required for kind {kind!r})")
        v = copy.deepcopy(o.get(k, default))
        kk = f"{key}.{k}"
        if k == "size":
            v = _vec(v, 3, where, kk)
            if min(v) < tmin:
                raise _err(where, kk, f"every extent must be >= {tmin} m, got {v}")
        elif k in ("radius",):
            v = _num(v, where, kk, tmin / 2, 10.0)
        elif k in ("height", "leg"):
            v = _num(v, where, kk, tmin, 10.0)
        elif k in ("color", "leg_color"):
            v = _color(v, where, kk)
        elif k == "colors":
            if not isinstance(v, list) or len(v) < 2:
                raise _err(where, kk, "expected a list of >= 2 RGB triples")
            v = [_color(c, where, f"{kk}[{i}]") for i, c in enumerate(v)]
        elif k in ("boards", "bands"):
            v = _int(v, where, kk, 1)
        elif k == "texture":
            if v and v not in textures:
                raise _err(where, kk, f"unknown texture {v!r}; defined: {', '.join(textures)}")
        out[k] = v
    if kind == "table" and out["leg"] * 2 > min(out["size"][:2]):
        raise _err(where, f"{key}.leg", "legs wider than half the table")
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
    _keys(cfg, set(ENV_KEYS), where, key)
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
        raise _err(where, f"{key}.textures", f"expected a table of texture specs, got {tex!r}")
    if "ceiling" not in tex:
        tex = {**tex, "ceiling": copy.deepcopy(DEFAULT_CEILING)}
    for need in ("wall", "floor"):
        if need not in tex:
            raise _err(where, f"{key}.textures.{need}", "missing texture spec")
    out["textures"] = {n: validate_texture(t, where, f"{key}.textures.{n}") for n, t in tex.items()}
    walls = cfg.get("walls", [])
    if not isinstance(walls, list) or not walls:
        raise _err(where, f"{key}.walls", "expected a non-empty list of wall tables")
    out["walls"] = []
    for i, w in enumerate(walls):
        kw = f"{key}.walls[{i}]"
        _keys(w, WALL_KEYS, where, kw)
        pts = w.get("points")
        if not isinstance(pts, list) or len(pts) < 2:
            raise _err(where, f"{kw}.points", "expected a list of >= 2 [x, y] points")
        pts = [[sc * v for v in _vec(p, 2, where, f"{kw}.points[{j}]")] for j, p in enumerate(pts)]
        closed = w.get("closed", False)
        if not isinstance(closed, bool):
            raise _err(where, f"{kw}.closed", f"expected true or false, got {closed!r}")
        th = _num(w.get("thickness", wt), where, f"{kw}.thickness", MIN_OBSTACLE_THICKNESS, 5)
        tx = w.get("texture", "wall")
        if tx not in out["textures"]:
            raise _err(
                where,
                f"{kw}.texture",
                f"unknown texture {tx!r}; defined: " + ", ".join(out["textures"]),
            )
        out["walls"].append({"points": pts, "closed": closed, "thickness": th, "texture": tx})
    objs = cfg.get("objects", [])
    if not isinstance(objs, list):
        raise _err(where, f"{key}.objects", "expected a list of object tables")
    out["objects"] = [
        _validate_object(o, where, f"{key}.objects[{i}]", out["textures"])
        for i, o in enumerate(objs)
    ]
    for o in out["objects"]:
        o["pose"] = [sc * o["pose"][0], sc * o["pose"][1], o["pose"][2]]
    xs = [p[0] for w in out["walls"] for p in w["points"]]
    ys = [p[1] for w in out["walls"] for p in w["points"]]
    box = [min(xs), min(ys), max(xs), max(ys)]  # what the walls enclose at most
    for i, o in enumerate(out["objects"]):
        x, y = o["pose"][:2]
        if not (box[0] <= x <= box[2] and box[1] <= y <= box[3]):
            raise _err(
                where, f"{key}.objects[{i}].pose",
                f"({x}, {y}) lies outside the walls (x in [{box[0]}, {box[2]}], y in "
                f"[{box[1]}, {box[3]}]); the camera would never see it",
            )  # fmt: skip
    spawn = cfg.get("spawn")
    if spawn is not None:
        if not isinstance(spawn, list) or not spawn:
            raise _err(where, f"{key}.spawn", "expected a non-empty list of [x0, y0, x1, y1]")
        out["spawn"] = []
        for i, r in enumerate(spawn):
            r = [sc * v for v in _vec(r, 4, where, f"{key}.spawn[{i}]")]
            if r[2] <= r[0] or r[3] <= r[1]:
                raise _err(where, f"{key}.spawn[{i}]", f"need x0 < x1 and y0 < y1, got {r}")
            if r[0] < box[0] or r[1] < box[1] or r[2] > box[2] or r[3] > box[3]:
                raise _err(
                    where, f"{key}.spawn[{i}]",
                    f"{r} reaches outside the walls ({box}); the car would start outside "
                    "the room",
                )  # fmt: skip
            out["spawn"].append(r)
    else:
        out["spawn"] = [box]
    return out


# ----------------------------------------------------------------------------- merging, files


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


@dataclass
class _ScenarioFile:
    name: str
    path: Path
    description: str
    envs: dict[str, dict]  # env name -> resolved config


RESERVED_NAME = "all"
"""Not a valid scenario or environment name: ``ppl-ood generate`` reads it as "every one"."""


def _valid_name(name: Any) -> bool:
    return (
        isinstance(name, str)
        and name.replace("_", "").replace("-", "").isalnum()
        and name != RESERVED_NAME
    )


def _load_file(path: Path) -> _ScenarioFile:
    where = str(path)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{where}: not valid TOML: {e}") from None
    _keys(doc, {"scenario", "base", "env"}, where, "")
    head = _keys(doc.get("scenario", {}), {"name", "description"}, where, "scenario")
    name = head.get("name", path.stem)
    if not _valid_name(name):
        raise _err(
            where,
            "scenario.name",
            f"expected a name of letters, digits, _ or - (not {RESERVED_NAME!r}), got {name!r}",
        )
    base = doc.get("base", {})
    if not isinstance(base, dict):
        raise _err(where, "base", "expected a table")
    raw = doc.get("env")
    if not isinstance(raw, dict) or not raw:
        raise _err(where, "env", "expected at least one [env.NAME] table")
    merged: dict[str, dict] = {}

    def resolve(en: str, chain: tuple[str, ...]) -> dict:
        if en in merged:
            return merged[en]
        t = raw[en]
        if not isinstance(t, dict):
            raise _err(where, f"env.{en}", "expected a table")
        parent = t.get("inherit")
        if parent is None:
            start = base
        else:
            if parent not in raw:
                raise _err(
                    where,
                    f"env.{en}.inherit",
                    f"unknown environment {parent!r}; defined: {', '.join(raw)}",
                )
            if parent in chain:
                raise _err(where, f"env.{en}.inherit", f"inheritance cycle {' -> '.join(chain)}")
            start = resolve(parent, (*chain, parent))
        m = _merge(start, {k: v for k, v in t.items() if k not in MERGE_KEYS})
        for k in ("walls", "objects"):
            add = t.get(f"add_{k}", [])
            if not isinstance(add, list):
                raise _err(where, f"env.{en}.add_{k}", "expected a list of tables")
            m[k] = list(m.get(k, [])) + copy.deepcopy(add)
        merged[en] = m
        return m

    envs = {}
    for en in raw:
        if not _valid_name(en):
            raise _err(
                where,
                f"env.{en}",
                f"environment names use letters, digits, _ or - and are not {RESERVED_NAME!r}",
            )
        try:
            envs[en] = validate_env(resolve(en, (en,)), where, f"env.{en}")
        except ScenarioError as e:
            if base or "inherit" in raw[en]:
                raise ScenarioError(
                    f"{e} (the value may come from [base] or the inherited environment)"
                ) from None
            raise
    return _ScenarioFile(name, path, str(head.get("description", "")), envs)


def _user_dirs(extra_dirs) -> list[Path]:
    dirs: list[Path] = []
    env = os.environ.get(ENV_VAR, "")
    for d in env.split(os.pathsep):
        if d.strip():
            dirs.append(Path(d.strip()).expanduser())
    if extra_dirs is not None:
        if isinstance(extra_dirs, str | os.PathLike):
            extra_dirs = [extra_dirs]
        dirs.extend(Path(d).expanduser() for d in extra_dirs)
    for d in dirs:
        if not d.is_dir():
            src = f"${ENV_VAR}" if str(d) in env else "extra_dirs"
            raise FileNotFoundError(
                f"{src}: scenario directory {str(d)!r} does not exist; "
                "create it or remove it from the list"
            )
    return dirs


def _all_scenarios(extra_dirs=None) -> dict[str, _ScenarioFile]:
    files = sorted(BUILTIN_DIR.glob("*.toml"))
    for d in _user_dirs(extra_dirs):
        files.extend(sorted(d.glob("*.toml")))
    out: dict[str, _ScenarioFile] = {}
    seen: set[Path] = set()
    for f in files:
        rf = f.resolve()
        if rf in seen:
            continue
        seen.add(rf)
        sc = _load_file(f)
        if sc.name in out:
            raise ScenarioError(
                f"scenario {sc.name!r} is defined twice: in {out[sc.name].path} and in {f}; "
                "rename one (set [scenario] name)"
            )
        out[sc.name] = sc
    return out


def list_scenarios(extra_dirs=None) -> dict[str, list[str]]:
    """Every scenario and its environments.

    Args:
        extra_dirs: A directory or list of directories with more ``*.toml`` scenario files (in
            addition to the built-ins and ``$PPL_OOD_SCENARIOS``).

    Returns:
        ``{scenario: sorted env names}``, scenarios sorted by name.
    """
    return {n: sorted(s.envs) for n, s in sorted(_all_scenarios(extra_dirs).items())}


def describe_scenarios(extra_dirs=None) -> dict[str, dict]:
    """Every scenario with its description, its file and its environments' descriptions.

    Args:
        extra_dirs: More scenario directories (see :func:`list_scenarios`).

    Returns:
        ``{scenario: {"description": str, "source": path of the TOML file,
        "envs": {env: description}}}``, scenarios and environments sorted by name.
    """
    return {
        n: {
            "description": s.description,
            "source": str(s.path),
            "envs": {e: s.envs[e]["description"] for e in sorted(s.envs)},
        }
        for n, s in sorted(_all_scenarios(extra_dirs).items())
    }


def get_env(scenario: str, env: str, extra_dirs=None) -> EnvSpec:
    """The resolved spec of one environment.

    Args:
        scenario: Scenario name (see :func:`list_scenarios`).
        env: Environment name within it.
        extra_dirs: More scenario directories (see :func:`list_scenarios`).

    Returns:
        The :class:`EnvSpec`.

    Raises:
        UnknownNameError: If the scenario or the environment does not exist (lists valid names).
        ScenarioError: If a scenario file is invalid.
    """
    allsc = _all_scenarios(extra_dirs)
    if scenario not in allsc:
        raise unknown_name("scenario", scenario, allsc)
    sc = allsc[scenario]
    if env not in sc.envs:
        raise unknown_name(f"env (of scenario {scenario!r})", env, sc.envs)
    names = sorted(sc.envs)
    return EnvSpec(scenario, env, names.index(env), _canon(sc.envs[env]), str(sc.path))
