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
by :mod:`ppl_ood.sim.checks` (unknown keys, types, ranges, a bound on every size, spawn areas
and objects inside the walls' closed polygon) and every error names the file and the key. See
:data:`ENV_KEYS`, :data:`OBJECT_KEYS` and :mod:`ppl_ood.sim.textures` for the keys.

User scenarios: every ``*.toml`` in the directories of the environment variable
``PPL_OOD_SCENARIOS`` (``os.pathsep``-separated) and in ``extra_dirs``. A scenario name may be
defined only once (a user file may not shadow a built-in).
"""

from __future__ import annotations

import copy
import json
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ppl_ood.config import unknown_name
from ppl_ood.sim.checks import (  # noqa: F401  (re-exported: the public names stay here too)
    DEFAULT_CEILING,
    ENV_KEYS,
    OBJECT_KEYS,
    TEXTURE_DEFAULTS,
    TEXTURE_KEYS,
    WALL_KEYS,
    ScenarioError,
    validate_env,
    validate_object,
    validate_texture,
)
from ppl_ood.sim.checks import check_keys as _keys
from ppl_ood.sim.checks import key_error as _err

BUILTIN_DIR = Path(__file__).resolve().parent / "scenarios"
ENV_VAR = "PPL_OOD_SCENARIOS"
CONFIG_VERSION = 1
"""Version of the resolved environment config (bump when its meaning changes)."""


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
# (the checks live in ppl_ood.sim.checks; their names are re-exported here)

MERGE_KEYS = {"inherit", "add_walls", "add_objects"}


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
