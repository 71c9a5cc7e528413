"""Open registries of the swappable parts: families, encoder posteriors, likelihoods, rules.

One mechanism serves all four. A :class:`Registry` maps a name to what is registered under it
(a class or a callable) and is filled by decorators::

    from ppl_ood import register_family, get_family

    @register_family("mine")
    class Mine(type(get_family("deterministic"))):
        ...

Every place that takes a name (the CLI, an experiment TOML, a checkpoint's ``meta.json``) looks
it up here, so a part registered by user code is usable everywhere a built-in one is. An unknown
name raises :class:`~ppl_ood.config.UnknownNameError` that lists the registered names and says how
to add one.

**User code is imported only by the user's own choice**: a module given with ``--plugin MODULE``
(any command), listed in an experiment's ``plugins = [...]``, or installed as an entry point of the
group ``ppl_ood.plugins`` (loaded at the first lookup). No file read by ppl-ood (checkpoint,
dataset, TOML value other than ``plugins``) ever causes an import: a checkpoint names its family
by its registered name, never by a ``module:attr`` path.

The built-ins are registered by importing their home module (``builtin``), which happens at the
first lookup, so this module stays free of torch (the simulator workers import ``ppl_ood`` too).
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Iterable, Iterator
from importlib import metadata
from typing import Any, TypeVar

from ppl_ood.config import UnknownNameError

T = TypeVar("T")

#: The entry-point group whose modules are imported at the first registry lookup.
ENTRY_POINT_GROUP = "ppl_ood.plugins"

_NAME_RE = r"^[a-z][a-z0-9_]*$"
_loaded_entry_points = False


class Registry:
    """Names -> registered objects, filled by :meth:`register`; built-ins loaded on first use.

    Args:
        kind: What is registered, for messages (``"family"``).
        builtin: Module whose import registers the built-ins (imported at the first lookup).
        decorator: Name of the public decorator, for the "how to add one" hint.

    The home module of the base class calls :meth:`bind` (before it registers the built-ins), so
    that this ground module never imports the layers above it.
    """

    def __init__(self, kind: str, builtin: str, decorator: str, pattern: str = _NAME_RE) -> None:
        self.kind, self.builtin, self.decorator = kind, builtin, decorator
        self._pattern = re.compile(pattern)
        self.base: type | None = None
        self._name_attr = "name"
        self._entries: dict[str, Any] = {}
        self._builtins_loaded = False

    def bind(self, base: type, name_attr: str = "name") -> None:
        """Accept only subclasses of ``base``; set ``cls.<name_attr> = name`` on registration."""
        self.base, self._name_attr = base, name_attr

    # ------------------------------------------------------------------ filling
    def register(self, name: str, obj: T | None = None, *, replace: bool = False) -> Any:
        """Register ``obj`` under ``name``; without ``obj``, return a decorator that does.

        Args:
            name: Lower-case identifier (``[a-z][a-z0-9_]*``; rules may also hold ``+``): it
                appears in file names, CLI options and checkpoints.
            obj: The class or callable.
            replace: Allow replacing an existing entry (default: an error).

        Raises:
            ValueError: On an ill-formed name, or a name already taken by another object.
            TypeError: If the object is not of this registry's kind.
        """
        if obj is None:
            return lambda o: self.register(name, o, replace=replace)
        if not isinstance(name, str) or not self._pattern.match(name):
            raise ValueError(
                f"{self.decorator}: name {name!r} must match {self._pattern.pattern} (a "
                "lower-case identifier such as 'my_part'; it appears in file names and options)"
            )
        if name in self._entries and self._entries[name] is not obj and not replace:
            raise ValueError(
                f"{self.decorator}: a {self.kind} named {name!r} is already registered "
                f"({_describe(self._entries[name])}); choose another name or pass replace=True"
            )
        self._load_builtins()
        if self.base is not None:
            if not (isinstance(obj, type) and issubclass(obj, self.base)):
                raise TypeError(
                    f"{self.decorator}({name!r}): expected a subclass of {self.base.__name__}, "
                    f"got {_describe(obj)}"
                )
            setattr(obj, self._name_attr, name)
        self._entries[name] = obj
        return obj

    def unregister(self, name: str) -> None:
        """Remove ``name`` (tests use it to restore a registry)."""
        self._entries.pop(name, None)

    # ------------------------------------------------------------------ lookup
    def _load_builtins(self) -> None:
        if not self._builtins_loaded:
            self._builtins_loaded = True
            importlib.import_module(self.builtin)

    def _ensure(self) -> None:
        self._load_builtins()
        load_entry_points()

    def get(self, name: Any, arg: str | None = None) -> Any:
        """The object registered under ``name``.

        Args:
            name: A registered name (or an ``Enum`` member whose value is one).
            arg: The argument's name for the message (``"--family"``); default the kind.

        Raises:
            UnknownNameError: The message lists the registered names and how to add one.
        """
        self._ensure()
        key = getattr(name, "value", name)
        if isinstance(key, str) and key in self._entries:
            return self._entries[key]
        raise self.unknown(name, arg)

    def unknown(self, name: Any, arg: str | None = None) -> UnknownNameError:
        """The error for an unknown ``name`` (lists the registered names, how to add one)."""
        self._ensure()
        names = ", ".join(sorted(self._entries)) or "(none)"
        return UnknownNameError(
            f"{arg or self.kind}: unknown name {getattr(name, 'value', name)!r}; valid names are: "
            f"{names} (registered {self.kind} names). Your own {self.kind}, defined in a "
            f"module, is registered with @{self.decorator}('name') and loaded with --plugin "
            'MODULE (or plugins = ["MODULE"] in an experiment TOML)'
        )

    def names(self) -> list[str]:
        """The registered names, sorted."""
        self._ensure()
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        self._ensure()
        return getattr(name, "value", name) in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def items(self) -> list[tuple[str, Any]]:
        """``(name, object)`` pairs, sorted by name."""
        self._ensure()
        return sorted(self._entries.items())


def _describe(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


# ----------------------------------------------------------------------------- the registries
FAMILIES = Registry("family", "ppl_ood.models.families", "register_family")
ENCODERS = Registry("encoder", "ppl_ood.inference.encoders", "register_encoder")
LIKELIHOODS = Registry("likelihood", "ppl_ood.models.pixel_likelihood", "register_likelihood")
#: Rule names may hold "+" (a combined rule such as ``deterministic+nll``).
RULES = Registry("rule", "ppl_ood.evaluation.rules", "register_rule", r"^[a-z][a-z0-9_+]*$")


def register_family(name: str, cls: Any = None, *, replace: bool = False) -> Any:
    """Register a :class:`~ppl_ood.models.families.base.PredictorFamily` subclass.

    Usable as ``@register_family("name")``. Sets ``cls.family_name = name``, the name its
    checkpoints carry. The same form serves the other three registries below.
    """
    return FAMILIES.register(name, cls, replace=replace)


def register_encoder(name: str, cls: Any = None, *, replace: bool = False) -> Any:
    """Register an :class:`~ppl_ood.inference.encoders.EncoderPosterior` subclass."""
    return ENCODERS.register(name, cls, replace=replace)


def register_likelihood(name: str, cls: Any = None, *, replace: bool = False) -> Any:
    """Register a :class:`~ppl_ood.models.pixel_likelihood.PixelLikelihood` subclass."""
    return LIKELIHOODS.register(name, cls, replace=replace)


def register_rule(name: str, cls: Any = None, *, replace: bool = False) -> Any:
    """Register a :class:`~ppl_ood.evaluation.rules.DecisionRule` subclass."""
    return RULES.register(name, cls, replace=replace)


# ----------------------------------------------------------------------------- plugins
class PluginError(ImportError):
    """A plugin module the user named could not be imported."""


def load_plugins(modules: Iterable[str], arg: str = "--plugin") -> list[str]:
    """Import the user's plugin modules (each registers its parts when imported).

    Args:
        modules: Importable module names (``my_pkg.my_family``); a module in the current folder
            is found too.
        arg: Where the names came from, for messages.

    Returns:
        The names imported.

    Raises:
        PluginError: If a module cannot be imported (the message names it and the fix).
    """
    import sys
    from pathlib import Path

    done = []
    for mod in modules:
        if not isinstance(mod, str) or not mod or "/" in mod or mod.endswith(".py"):
            raise PluginError(
                f"{arg}: {mod!r} is not a module name; pass a dotted module name such as "
                "'my_plugin' (a file my_plugin.py in the current folder or on PYTHONPATH)"
            )
        cwd = str(Path.cwd())
        if cwd not in sys.path:
            sys.path.append(cwd)
        try:
            importlib.import_module(mod)
        except ImportError as e:
            raise PluginError(
                f"{arg}: cannot import plugin module {mod!r} ({e}); put it on PYTHONPATH or in "
                "the current folder"
            ) from e
        done.append(mod)
    return done


def load_entry_points() -> None:
    """Import every module registered under the ``ppl_ood.plugins`` entry-point group (once)."""
    global _loaded_entry_points
    if _loaded_entry_points:
        return
    _loaded_entry_points = True
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        ep.load()
