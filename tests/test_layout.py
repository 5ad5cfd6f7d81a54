"""The layering rules of issue #11, read from the source with ``ast`` (nothing is imported).

The installed package ``sgi`` maps folders to packages through pyproject's
``package-dir``: ``common/`` is ``sgi`` (its core, ``sgi.codec`` and
``sgi.transport``), and ``server/``, ``client/``, ``netem/``, ``tools/`` are
``sgi.server``, ``sgi.client``, ``sgi.netem``, ``sgi.tools``.  The rules:

- the core (everything under ``common/``) opens no socket, starts no process
  or thread and draws nothing: it imports none of socket, asyncio,
  subprocess, threading, multiprocessing, concurrent.futures, matplotlib;
- the core imports no adapter and not the tool (``sgi.server``,
  ``sgi.client``, ``sgi.netem``, ``sgi.tools``), and ``sgi.codec`` not
  ``sgi.transport`` either; the adapters do not import the tool;
- no two modules of the package import each other, directly or round a
  longer cycle (every import counts, also one inside a function);
- only ``sgi.tools.launch`` starts processes, and ``sgi.server.cli``, whose
  encode child is the adapter's own;
- every folder with an ``__init__.py`` is a package pyproject lists, under
  the name its ``package-dir`` mapping gives, and every listed package is a
  folder there (with an ``__init__.py``, or of data only, as ``sgi.data``).

Known violations, being fixed elsewhere, are in :data:`KNOWN_VIOLATIONS`: a
test there is expected to fail, and once the code is fixed it passes and
pytest reports the XPASS as a failure; then delete the entry.
"""

from __future__ import annotations

import ast
import tomllib
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: The per-module rules, each a test below named ``test_<rule>``.
RULES = (
    "core_does_no_io",
    "codec_is_upstream_of_transport",
    "core_imports_no_adapter_or_tool",
    "adapters_import_no_tool",
    "on_no_import_cycle",
    "starts_no_process",
)
#: (rule, module) -> why it fails today: the test is marked xfail(strict=True),
#: so the day it is fixed pytest fails with XPASS(strict); then remove the entry.
#: Empty at the moment: common/transport/streaming.py, the one known case when
#: this test was written (it imported threading), was fixed first.
KNOWN_VIOLATIONS: dict[tuple[str, str], str] = {}

#: Top-level modules the core never imports: sockets, processes, threads, plotting.
IO_MODULES = frozenset(
    {"socket", "asyncio", "subprocess", "threading", "multiprocessing", "matplotlib"}
)
#: Dotted modules the core never imports, beside :data:`IO_MODULES`.
IO_SUBMODULES = frozenset({"concurrent.futures"})
ADAPTERS = ("sgi.server", "sgi.client", "sgi.netem")
TOOL = "sgi.tools"
#: The modules that may start processes.  ``sgi.client.render_worker``: the
#: client's renders run in a child of their own, so the renderer's memory and
#: CPU are not the client's (issues 14 and 15).
PROCESS_STARTERS = frozenset({"sgi.tools.launch", "sgi.server.cli", "sgi.client.render_worker"})
#: Functions of ``os`` that start a process (or replace this one).
OS_PROCESS_FUNCTIONS = frozenset(
    {
        "fork",
        "forkpty",
        "system",
        "popen",
        "posix_spawn",
        "posix_spawnp",
        *(
            f"{verb}{s}"
            for verb in ("exec", "spawn")
            for s in ("l", "le", "lp", "lpe", "v", "ve", "vp", "vpe")
        ),
    }
)
#: Methods of asyncio (the module or a loop) that start a process.
ASYNCIO_PROCESS_METHODS = frozenset(
    {"create_subprocess_exec", "create_subprocess_shell", "subprocess_exec", "subprocess_shell"}
)


# --------------------------------------------------------------------------- the source


def _setuptools() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


@dataclass
class Module:
    """One module of the package as its source says."""

    name: str  # dotted, e.g. "sgi.codec.mesh"
    path: Path
    is_package: bool  # an __init__.py
    #: Every dotted name an import statement names, resolved to absolute:
    #: ``from a.b import c`` gives ``a.b`` and ``a.b.c``.
    imports: set[str] = field(default_factory=set)
    #: The package's modules it imports, the most specific one per name imported.
    edges: set[str] = field(default_factory=set)
    #: Dotted names of what it calls, as written (``os.system``, ``loop.subprocess_exec``).
    calls: set[str] = field(default_factory=set)

    @property
    def package(self) -> str:
        return self.name if self.is_package else self.name.rpartition(".")[0]

    @property
    def in_core(self) -> bool:
        return not any(within(self.name, top) for top in (*ADAPTERS, TOOL))


def within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def _package_folders() -> dict[str, Path]:
    """Package name -> folder, for every folder with an __init__.py under a mapped root."""
    out = {}
    for root_name, folder in _setuptools()["package-dir"].items():
        root = REPO / folder
        for init in sorted(root.rglob("__init__.py")):
            if "__pycache__" in init.parts:
                continue
            relative = init.parent.relative_to(root).parts
            out[".".join((root_name, *relative))] = init.parent
    return out


def _resolve_from(module: Module, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.package.split(".")
    if node.level > 1:
        base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def _dotted(node: ast.expr) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        head = _dotted(node.value)
        return None if head is None else f"{head}.{node.attr}"
    return None


def _internal(name: str, found) -> str | None:
    """The longest prefix of ``name`` that is a module of the package."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in found:
            return candidate
    return None


@cache
def modules() -> dict[str, Module]:
    """Every module of the installed package, with what it imports and calls."""
    found: dict[str, Module] = {}
    for package, folder in _package_folders().items():
        for path in sorted(folder.glob("*.py")):
            is_package = path.name == "__init__.py"
            name = package if is_package else f"{package}.{path.stem}"
            found[name] = Module(name, path, is_package)
    for module in found.values():
        tree = ast.parse(module.path.read_text(), filename=str(module.path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
                module.imports.update(names)
            elif isinstance(node, ast.ImportFrom):
                base = _resolve_from(module, node)
                # ``from pkg import sub`` imports the module pkg.sub where there is one,
                # else the names come from pkg itself.
                names = [f"{base}.{alias.name}" for alias in node.names]
                module.imports.update([base, *names])
            elif isinstance(node, ast.Call):
                if (called := _dotted(node.func)) is not None:
                    module.calls.add(called)
                continue
            else:
                continue
            module.edges.update(filter(None, (_internal(n, found) for n in names)))
        module.edges.discard(module.name)
    return found


def cycle_through(name: str) -> list[str] | None:
    """An import cycle from ``name`` back to it, e.g. ``[a, b, c, a]``, or None.

    A depth-first search from ``name``'s imports: ``name`` is on a cycle
    exactly when the search reaches it again, and the parents the search
    recorded give the way round.
    """
    graph = modules()
    parent: dict[str, str] = {}
    todo = [(name, nxt) for nxt in sorted(graph[name].edges, reverse=True)]
    while todo:
        came_from, node = todo.pop()
        if node in parent:
            continue
        parent[node] = came_from
        if node == name:
            way = [name]
            while (way[-1] != name) or len(way) == 1:
                way.append(parent[way[-1]])
            return way[::-1]
        todo += [(node, nxt) for nxt in sorted(graph[node].edges, reverse=True) if nxt in graph]
    return None


# --------------------------------------------------------------------------- parametrization


def _cases(rule: str, names) -> list:
    cases = []
    for name in sorted(names):
        reason = KNOWN_VIOLATIONS.get((rule, name))
        marks = [pytest.mark.xfail(strict=True, reason=reason)] if reason else []
        cases.append(pytest.param(name, id=name, marks=marks))
    return cases


def _all(predicate=lambda m: True) -> list[str]:
    return [name for name, m in modules().items() if predicate(m)]


# --------------------------------------------------------------------------- the rules


def test_known_violations_name_a_rule_and_a_module_that_exist():
    stale = [key for key in KNOWN_VIOLATIONS if key[0] not in RULES or key[1] not in modules()]
    assert not stale, f"entries of KNOWN_VIOLATIONS that match no test: {stale}"


def test_the_scan_sees_the_whole_package():
    # Guards the rules below against vacuous passes: they read real modules.
    found = modules()
    for expected in (
        "sgi",
        "sgi.codec.mesh",
        "sgi.transport.wire",
        "sgi.server.cli",
        "sgi.client.cli",
        "sgi.netem.cli",
        "sgi.tools.cli",
        "sgi.tools.launch",
        "sgi.tools.studies.sweep",
    ):
        assert expected in found, expected
    assert "sgi.codec.mesh" in found["sgi.tools.studies.sweep"].edges
    assert "subprocess" in found["sgi.tools.launch"].imports


@pytest.mark.parametrize("name", _cases("core_does_no_io", _all(lambda m: m.in_core)))
def test_core_does_no_io(name):
    imports = modules()[name].imports
    banned = sorted(i for i in imports if i.split(".")[0] in IO_MODULES or i in IO_SUBMODULES)
    assert not banned, f"{name} imports {banned}"


@pytest.mark.parametrize(
    "name", _cases("codec_is_upstream_of_transport", _all(lambda m: within(m.name, "sgi.codec")))
)
def test_codec_is_upstream_of_transport(name):
    above = ("sgi.transport", *ADAPTERS, TOOL)
    bad = sorted(i for i in modules()[name].imports if any(within(i, a) for a in above))
    assert not bad, f"{name} imports {bad}"


@pytest.mark.parametrize(
    "name", _cases("core_imports_no_adapter_or_tool", _all(lambda m: m.in_core))
)
def test_core_imports_no_adapter_or_tool(name):
    bad = sorted(i for i in modules()[name].imports if any(within(i, a) for a in (*ADAPTERS, TOOL)))
    assert not bad, f"{name} imports {bad}"


@pytest.mark.parametrize(
    "name",
    _cases(
        "adapters_import_no_tool",
        _all(lambda m: any(within(m.name, a) for a in ADAPTERS)),
    ),
)
def test_adapters_import_no_tool(name):
    bad = sorted(i for i in modules()[name].imports if within(i, TOOL))
    assert not bad, f"{name} imports {bad}"


@pytest.mark.parametrize("name", _cases("on_no_import_cycle", _all()))
def test_on_no_import_cycle(name):
    cycle = cycle_through(name)
    assert cycle is None, f"{name} is on the import cycle {' -> '.join(cycle)}"


@pytest.mark.parametrize(
    "name", _cases("starts_no_process", _all(lambda m: m.name not in PROCESS_STARTERS))
)
def test_starts_no_process(name):
    module = modules()[name]
    imported = sorted(
        i
        for i in module.imports
        if i.split(".")[0] in ("subprocess", "multiprocessing")
        or (i.startswith("os.") and i[3:] in OS_PROCESS_FUNCTIONS)
    )
    called = sorted(
        c
        for c in module.calls
        if (c.startswith("os.") and c[3:] in OS_PROCESS_FUNCTIONS)
        or c.rpartition(".")[2] in ASYNCIO_PROCESS_METHODS
    )
    assert not (imported or called), f"{name} starts processes: {imported + called}"


def test_every_package_folder_is_listed_in_pyproject_with_its_mapping():
    setuptools = _setuptools()
    listed = set(setuptools["packages"])
    folders = _package_folders()
    assert sorted(set(folders) - listed) == [], "folders with __init__.py missing in pyproject"
    # Each listed package resolves, through the most specific package-dir entry,
    # to an existing folder: the one with its __init__.py, or a folder of data
    # only (sgi.data, a namespace package that ships Spot).
    mapping = setuptools["package-dir"]
    for package in sorted(listed):
        root = max((r for r in mapping if within(package, r)), key=len)
        rest = package[len(root) :].lstrip(".").split(".") if package != root else []
        folder = REPO / mapping[root] / Path(*rest)
        assert folder.is_dir(), f"{package}: no folder {folder.relative_to(REPO)}"
        if package in folders:
            assert folders[package] == folder, (package, folders[package], folder)


# --------------------------------------------------------------------------- the checker


def test_the_cycle_finder_finds_every_module_on_a_planted_cycle_and_no_other(monkeypatch):
    # a -> b -> c -> a, and d on the longer a -> d -> c -> a that a search
    # entering at a closes only through c; e <-> f; g imports into a cycle
    # without being on one; h, i, j form a diamond-free chain.
    planted = {
        "a": ["b", "d"],
        "b": ["c"],
        "c": ["a"],
        "d": ["c"],
        "e": ["f"],
        "f": ["e"],
        "g": ["a", "h"],
        "h": ["i", "j"],
        "i": ["j"],
        "j": [],
    }
    graph = {n: Module(n, Path(f"{n}.py"), False, edges=set(e)) for n, e in planted.items()}
    monkeypatch.setattr(f"{__name__}.modules", lambda: graph)
    on_cycle = {}
    for name in planted:
        cycle = cycle_through(name)
        if cycle is not None:
            # A real way round: starts and ends at name, each step an import.
            assert cycle[0] == cycle[-1] == name
            assert all(b in planted[a] for a, b in zip(cycle, cycle[1:], strict=False))
            on_cycle[name] = cycle
    assert sorted(on_cycle) == ["a", "b", "c", "d", "e", "f"]
    assert on_cycle["e"] == ["e", "f", "e"]


def test_relative_imports_resolve_against_the_importing_package():
    module = Module("sgi.codec.mesh", Path("mesh.py"), is_package=False)
    init = Module("sgi.codec", Path("__init__.py"), is_package=True)
    (one_up, two_up, here) = ast.parse(
        "from ..transport import wire\nfrom .. import errors\nfrom . import x"
    ).body
    assert _resolve_from(module, one_up) == "sgi.transport"
    assert _resolve_from(module, two_up) == "sgi"
    assert _resolve_from(module, here) == "sgi.codec"
    assert _resolve_from(init, here) == "sgi.codec"
