"""The packages' layers, as declared, kept: every import of service/ and client/ read with ``ast``.

``DEPENDS`` is the one declaration of the order (docs/architecture.md, "Layers", is generated from it and
from what this file measures: ``python -m tests.test_layers``). A package may import the packages it sits
on and everything below them, never one above or beside it; the base modules import nothing of the
service and everything may import them. Imports inside functions count, relative and absolute alike,
and ``from . import x`` resolves to the submodule ``x`` where there is one. The client (``aerorom_client``)
imports nothing of the service; no product module imports ``tools`` (tools may import anything).
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import pytest

ROOT = Path(__file__).resolve().parent.parent
SERVICE, CLIENT = ROOT / "service", ROOT / "client"

#: root modules of aerorom_service that import nothing of it ("__init__" is the root package: __version__)
BASE = ("__init__", "options", "progress", "helpformat", "timeseries")
#: package -> the packages it sits on directly (it may import those and, transitively, what they sit on)
DEPENDS: Mapping[str, tuple[str, ...]] = {
    "rom": (),
    "online": ("rom",),
    "fit": ("rom",),
    "fom": ("fit",),
    "campaign": ("fom",),
    "offline": ("campaign", "online"),
    "assess": ("offline",),
    "telemetry": ("online",),
    "serve": ("telemetry",),
    "defaults": ("offline",),
    "fmi": ("serve",),
    "cli": ("assess", "serve", "defaults", "fmi"),
}


def allowed(depends: Mapping[str, tuple[str, ...]] = DEPENDS) -> dict[str, set[str]]:
    """Package -> every package it may import (the transitive closure of ``depends``, plus the base modules)."""
    out: dict[str, set[str]] = {b: set() for b in BASE}

    def closure(p: str, seen: tuple[str, ...] = ()) -> set[str]:
        if p in seen:
            raise ValueError(f"the declared order has a cycle: {' -> '.join(seen + (p,))}")
        if p in BASE:
            return set()
        acc = set(BASE)
        for q in depends[p]:
            acc |= {q} | closure(q, seen + (p,))
        return acc

    for p in depends:
        out[p] = closure(p)
    return out


def module_of(path: Path, top: Path) -> tuple[tuple[str, ...], bool]:
    """``(parts, is_package)`` of the module at ``path`` under the package folder ``top``."""
    parts = path.relative_to(top).with_suffix("").parts
    if parts[-1] == "__init__":
        return parts[:-1], True
    return parts, False


def _resolve(top: Path, parts: tuple[str, ...], names: Iterable[str]) -> Iterator[tuple[str, ...]]:
    """``from <parts> import names``: the submodule where a name is one, else the module ``parts`` itself."""
    plain = True
    for n in names:
        if (top.joinpath(*parts, n + ".py")).is_file() or (top.joinpath(*parts, n)).is_dir():
            yield parts + (n,)
        elif plain:
            plain = False
            yield parts


def imports(source: str, parts: tuple[str, ...], is_package: bool, top: Path, name: str) -> list[tuple[int, str, tuple[str, ...] | None]]:
    """Every import in ``source`` (module ``parts`` of the package ``name`` at ``top``), anywhere in it.

    Items are ``(line, absolute name, parts inside the package or None if outside)``.
    """
    out = []
    here = parts if is_package else parts[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for a in node.names:
                mod = a.name.split(".")
                out.append((node.lineno, a.name, tuple(mod[1:]) if mod[0] == name else None))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)] if node.level > 1 else here
                if node.level - 1 > len(here):
                    raise ValueError(f"line {node.lineno}: relative import beyond the top of {name}")
                target = tuple(base) + (tuple(node.module.split(".")) if node.module else ())
                for t in _resolve(top, target, [a.name for a in node.names]):
                    out.append((node.lineno, ".".join((name,) + t), t))
            else:
                mod = (node.module or "").split(".")
                if mod[0] == name:
                    for t in _resolve(top, tuple(mod[1:]), [a.name for a in node.names]):
                        out.append((node.lineno, ".".join((name,) + t), t))
                else:
                    out.append((node.lineno, node.module or "", None))
    return out


def package_of(parts: tuple[str, ...]) -> str:
    """The layer unit of a module inside aerorom_service: its top folder, or the root module itself."""
    return parts[0] if parts else "__init__"


def service_edges(top: Path = SERVICE, sources: Mapping[str, str] | None = None):
    """``[(from_package, to_package, "file:line")]`` for every import between two packages of aerorom_service.

    ``sources`` (relative path -> text) replaces reading ``top`` (tests feed fake modules through it).
    """
    files = sources if sources is not None else {
        str(p.relative_to(top)): p.read_text() for p in sorted(top.rglob("*.py")) if "__pycache__" not in p.parts}
    edges = []
    for rel, text in files.items():
        parts, is_pkg = module_of(top / rel, top)
        src = package_of(parts)
        for line, _, t in imports(text, parts, is_pkg, top, "aerorom_service"):
            if t is None:
                continue
            dst = package_of(t)
            if dst != src:
                edges.append((src, dst, f"{rel}:{line}"))
    return edges


def violations(edges, depends: Mapping[str, tuple[str, ...]] = DEPENDS) -> list[str]:
    ok = allowed(depends)
    out = []
    for src, dst, where in edges:
        if src not in ok:
            out.append(f"{where}: package {src!r} is not in the declared order (tests/test_layers.py DEPENDS)")
        elif dst not in ok:
            out.append(f"{where}: imports {dst!r}, which is not in the declared order")
        elif dst not in ok[src]:
            out.append(f"{where}: {src} imports {dst}, which is not below it")
    return out


def cycles(edges) -> list[list[str]]:
    """The package cycles of ``edges`` (each once, as a path from its smallest name)."""
    graph: dict[str, set[str]] = {}
    for src, dst, _ in edges:
        graph.setdefault(src, set()).add(dst)
    found = set()
    out = []

    def walk(start, node, path):
        for nxt in sorted(graph.get(node, ())):
            if nxt == start:
                key = frozenset(path)
                if key not in found:
                    found.add(key)
                    out.append(path + [start])
            elif nxt not in path and nxt > start:
                walk(start, nxt, path + [nxt])

    for s in sorted(graph):
        walk(s, s, [s])
    return out


def foreign_imports(top: Path, name: str, forbidden: tuple[str, ...]) -> list[str]:
    """Imports of ``forbidden`` top-level names from the package ``name`` at ``top``."""
    out = []
    for p in sorted(top.rglob("*.py")):
        if "__pycache__" in p.parts or ".egg-info" in str(p):
            continue
        parts, is_pkg = module_of(p, top)
        for line, absname, _ in imports(p.read_text(), parts, is_pkg, top, name):
            if absname.split(".")[0] in forbidden:
                out.append(f"{p.relative_to(top.parent)}:{line}: imports {absname}")
    return out


def table(edges=None) -> str:
    """The measured package dependencies, one line a package (docs/architecture.md)."""
    edges = service_edges() if edges is None else edges
    deps: dict[str, set[str]] = {}
    for src, dst, _ in edges:
        deps.setdefault(src, set()).add(dst)
    order = list(BASE) + list(DEPENDS)
    lines = ["client      -> (nothing of the service)"]
    for p in order:
        if p in BASE:
            continue
        got = deps.get(p, set())
        below = [q for q in order if q in got and q not in BASE]
        base = [q if q != "__init__" else "__version__" for q in BASE if q in got]
        lines.append(f"{p:<11} -> {', '.join(below) or '-'}" + (f"   (base: {', '.join(base)})" if base else ""))
    return "\n".join(lines)


# -- the tree as it is --------------------------------------------------------------------------------


def test_the_client_imports_nothing_of_the_service():
    assert foreign_imports(CLIENT, "aerorom_client", ("aerorom_service",)) == []


def test_no_product_module_imports_tools():
    assert foreign_imports(SERVICE, "aerorom_service", ("tools",)) == []
    assert foreign_imports(CLIENT, "aerorom_client", ("tools",)) == []


def test_every_package_is_declared():
    declared = set(BASE) | set(DEPENDS)
    found = {package_of(module_of(p, SERVICE)[0]) for p in SERVICE.rglob("*.py") if "__pycache__" not in p.parts}
    assert found <= declared, sorted(found - declared)


def test_every_import_respects_the_declared_order():
    edges = service_edges()
    assert edges, "no imports between packages found: the walk is broken"
    assert violations(edges) == []


def test_there_is_no_cycle_between_packages():
    assert cycles(service_edges()) == []


# -- and the checks can fail ----------------------------------------------------------------------------


def test_a_fake_violating_import_is_caught():
    fake = {
        "rom/model.py": "def f():\n    from ..offline.builder import build_rom\n",  # inside a function, relative
        "online/evaluator.py": "import aerorom_service.assess.core\n",  # absolute
        "serve/registry.py": "from .. import defaults\n",  # `from . import x`: the subpackage
        "fom/segments.py": "from aerorom_service.offline import kriging\n",
    }
    found = violations(service_edges(sources=fake))
    assert [v.split(":")[0] for v in found] == list(fake), found
    assert "rom imports offline" in found[0] and "serve imports defaults" in found[2]


def test_allowed_imports_pass_and_base_modules_resolve():
    fake = {
        "offline/builder.py": "from ..rom.model import q0_at\nfrom .. import __version__\nfrom ..progress import Progress\n",
        "cli.py": "from .serve import add_serve_parser\nfrom . import options\n",
        "fom/segments.py": "from ..fit.kriging import fit_surfaces\nimport numpy\n",
    }
    edges = service_edges(sources=fake)
    assert {(s, d) for s, d, _ in edges} == {("offline", "rom"), ("offline", "__init__"), ("offline", "progress"),
                                            ("cli", "serve"), ("cli", "options"), ("fom", "fit")}
    assert violations(edges) == []


def test_a_cycle_is_caught_in_the_imports_and_in_the_declaration():
    fake = {"rom/model.py": "from ..online.kriging import X\n", "online/evaluator.py": "from ..rom.model import Y\n"}
    assert cycles(service_edges(sources=fake)) == [["online", "rom", "online"]]
    with pytest.raises(ValueError, match="cycle"):
        allowed({**DEPENDS, "rom": ("online",)})


def test_a_client_importing_the_service_or_tools_is_caught(tmp_path):
    (tmp_path / "client.py").write_text("def f():\n    from aerorom_service.rom.file import load_rom\n")
    (tmp_path / "aio.py").write_text("import tools.bench\n")
    assert len(foreign_imports(tmp_path, "aerorom_client", ("aerorom_service",))) == 1
    assert len(foreign_imports(tmp_path, "aerorom_client", ("tools",))) == 1


if __name__ == "__main__":  # the table in docs/architecture.md
    print(table())
