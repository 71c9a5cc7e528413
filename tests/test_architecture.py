"""The layers of docs/architecture.md, checked on the source: no import cycles, no layer importing
upwards, no private name imported across modules.

Every import counts, also those inside functions (a local import can hide a cycle as well as a
top-level one). Modules are found from the package layout of pyproject.toml: ``ppl_ood/``,
``models/`` (= ``ppl_ood.models``) and ``inference/`` (= ``ppl_ood.inference``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"ppl_ood": "ppl_ood", "ppl_ood.models": "models", "ppl_ood.inference": "inference"}

#: Layers from the ground up; a module may import its own layer and the layers before it.
LAYERS = [
    ("ground", ["ppl_ood", "ppl_ood.task", "ppl_ood.config", "ppl_ood.atomic", "ppl_ood.lock",
                "ppl_ood.ray_engine",
                "ppl_ood.registry", "ppl_ood.parallel", "ppl_ood.checkpoint"]),
    ("sim", ["ppl_ood.sim"]),
    ("data", ["ppl_ood.data"]),
    ("evaluation", ["ppl_ood.evaluation"]),
    ("models", ["ppl_ood.models"]),
    ("inference", ["ppl_ood.inference"]),
    ("figures", ["ppl_ood.figures"]),
    ("workflow", ["ppl_ood.workflow", "ppl_ood.testing", "ppl_ood.closed_loop"]),
    ("experiment", ["ppl_ood.experiment"]),
    ("tutorial", ["ppl_ood.tutorial"]),
    ("cli", ["ppl_ood.cli"]),
]  # fmt: skip
#: Lower layers that a layer must not import although they are below it (the simulator and the
#: data layer stay free of the models, so simulator workers stay light; the models never read
#: the simulator or the data layer).
FORBIDDEN = {
    "models": {"sim", "data"},
    "evaluation": {"sim", "data"},
    "inference": {"sim", "data"},
    "figures": {"sim", "data", "models", "inference"},
}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg, folder in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([pkg, *parts])] = path
    return mods


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[str, str | None]]:
    """(module imported, name imported from it or None) for every import in the file."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.append((sub, None) if sub in MODULES else (node.module, a.name))
    return [(m, n) for m, n in out if m in MODULES and m != name]


GRAPH = {name: {m for m, _ in _imports(name, path)} for name, path in MODULES.items()}


def layer_of(mod: str) -> int:
    best, best_len = None, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (mod == p or mod.startswith(p + ".")) and len(p) > best_len:
                best, best_len = i, len(p)
    assert best is not None, f"{mod}: in no layer of tests/test_architecture.py; add it"
    return best


def test_every_module_is_in_a_layer():
    for mod in MODULES:
        layer_of(mod)


def test_no_import_cycles():
    index, low, stack, on, cycles, counter = {}, {}, [], set(), [], [0]

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in GRAPH:
        if v not in index:
            visit(v)
    assert cycles == [], f"import cycles: {cycles}"


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_no_layer_imports_upwards_or_sideways(mod):
    mine = layer_of(mod)
    name = LAYERS[mine][0]
    for dep in GRAPH[mod]:
        theirs = layer_of(dep)
        assert theirs <= mine, f"{mod} ({name}) imports {dep} ({LAYERS[theirs][0]}), a layer above"
        assert LAYERS[theirs][0] not in FORBIDDEN.get(name, set()), f"{mod} imports {dep}"


def test_the_simulator_and_the_ground_do_not_import_torch_or_pyro_when_loaded():
    """Simulator workers import ppl_ood, ppl_ood.sim and ppl_ood.data: no torch at import time
    (a function that needs torch, e.g. saving a checkpoint, imports it when called)."""
    for mod, path in MODULES.items():
        if mod == "ppl_ood.data.loader":  # the torch side of the data layer (Motions tensors)
            continue
        if mod.startswith(("ppl_ood.sim", "ppl_ood.data")) or layer_of(mod) == 0:
            body = ast.parse(path.read_text()).body
            names = {a.name.split(".")[0] for n in body if isinstance(n, ast.Import)
                     for a in n.names}  # fmt: skip
            names |= {n.module.split(".")[0] for n in body
                      if isinstance(n, ast.ImportFrom) and n.module}  # fmt: skip
            assert not names & {"torch", "pyro"}, f"{mod} imports {names & {'torch', 'pyro'}}"


def test_no_private_name_is_imported_across_modules():
    bad = []
    for name, path in MODULES.items():
        for mod, attr in _imports(name, path):
            if attr and attr.startswith("_") and not attr.startswith("__"):
                bad.append(f"{name} imports {mod}.{attr}")
    for folder in ("scripts", "tests"):
        for path in (ROOT / folder).rglob("*.py"):
            for mod, attr in _imports(path.stem, path):
                if attr and attr.startswith("_") and not attr.startswith("__"):
                    bad.append(f"{path.relative_to(ROOT)} imports {mod}.{attr}")
    assert bad == []


def test_the_command_line_and_the_simulator_workers_load_without_torch():
    import subprocess
    import sys

    code = (
        "import sys, ppl_ood, ppl_ood.cli, ppl_ood.sim.world, ppl_ood.data.generate; "
        "sys.exit(int('torch' in sys.modules or 'pyro' in sys.modules))"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
