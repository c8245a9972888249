"""The import floors, read from the sources with ``ast`` (no module is imported).

``shared_schema`` is the ground floor; ``imaging_host``, ``control_host`` and ``sim_devices`` stand on
it and never on each other; ``sarcoscan`` (the command line) is on top. Inside ``sim_devices`` the world
sits below the fault layer and the emulators, and inside ``sarcoscan`` only ``cli.py`` loads the
command modules. Every import counts — at module level, inside functions, under ``TYPE_CHECKING``,
relative ones, and ``importlib.import_module`` with a literal (or literal-prefixed) name.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROJECT = ("shared_schema", "imaging_host", "control_host", "sim_devices", "sarcoscan")
MIDDLE = ("imaging_host", "control_host", "sim_devices")


@dataclass(frozen=True)
class Import:
    """One imported module name, where it is imported."""

    source: Path     # relative to the repository root
    line: int
    module: str      # dotted; for ``from a import b`` both ``a`` and ``a.b`` are listed (b may be a module)

    def __str__(self) -> str:
        return f"{self.source}:{self.line}: imports {self.module}"


def _module_of(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve_relative(path: Path, root: Path, level: int, module: str | None) -> str:
    """The absolute name of ``from <level dots><module> import …`` written in ``path``."""
    package = _module_of(path, root).split(".")
    if path.name != "__init__.py":
        package.pop()          # a module's relative imports start from its package
    base = package[: len(package) - (level - 1)]
    return ".".join([*base, module] if module else base)


def _literal_prefix(node: ast.expr) -> str | None:
    """``"a.b"`` → ``a.b``; ``f"a.b.{x}"`` → ``a.b`` (the part fixed in the source); else None."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr) and node.values:
        head = node.values[0]
        if isinstance(head, ast.Constant) and isinstance(head.value, str):
            return head.value.rstrip(".") or None
    return None


def imports_of(path: Path, root: Path = ROOT) -> list[Import]:
    """Every module name the file at ``path`` (under ``root``, the top of the import path) imports."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    rel = path.relative_to(root)
    out: list[Import] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend(Import(rel, node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve_relative(path, root, node.level, node.module) if node.level else (node.module or "")
            out.append(Import(rel, node.lineno, base))
            out.extend(Import(rel, node.lineno, f"{base}.{alias.name}") for alias in node.names if alias.name != "*")
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
            if name in ("import_module", "__import__"):
                literal = _literal_prefix(node.args[0])
                if literal is not None:
                    out.append(Import(rel, node.lineno, literal))
    return out


def _sources(*parts: str) -> list[Path]:
    files = sorted(ROOT.joinpath(*parts).rglob("*.py"))
    assert files, f"no sources under {'/'.join(parts)}"
    return files


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _violations(files: list[Path], forbidden: tuple[str, ...]) -> list[str]:
    return sorted({str(i) for f in files for i in imports_of(f) if any(_within(i.module, p) for p in forbidden)})


# ------------------------------------------------------------------ the reader itself


def test_the_reader_sees_every_form_of_import(tmp_path: Path) -> None:
    """The parser finds plain, from-, relative, nested, TYPE_CHECKING and importlib imports."""
    pkg = tmp_path / "pkg" / "sub"
    pkg.mkdir(parents=True)
    src = pkg / "mod.py"
    src.write_text(
        "import os.path\n"
        "from typing import TYPE_CHECKING\n"
        "from . import sibling\n"
        "from ..other import thing\n"
        "if TYPE_CHECKING:\n"
        "    from alpha.beta import Gamma\n"
        "def f(name):\n"
        "    import delta\n"
        "    importlib.import_module(f'eps.zeta.{name}')\n"
        "    return importlib.import_module(name)\n",
        encoding="utf-8")
    found = {(i.line, i.module) for i in imports_of(src, tmp_path)}
    assert {(1, "os.path"), (3, "pkg.sub"), (3, "pkg.sub.sibling"), (4, "pkg.other"), (4, "pkg.other.thing"),
            (6, "alpha.beta"), (6, "alpha.beta.Gamma"), (8, "delta"), (9, "eps.zeta")} <= found
    assert not any(line == 10 for line, _ in found)   # a name only known at run time is not a literal


# ------------------------------------------------------------------ the floors


def test_shared_schema_imports_no_other_project_package() -> None:
    assert _violations(_sources("shared_schema"), tuple(p for p in PROJECT if p != "shared_schema")) == []


@pytest.mark.parametrize("package", MIDDLE)
def test_a_host_or_the_simulator_imports_only_shared_schema_of_the_project(package: str) -> None:
    others = tuple(p for p in PROJECT if p not in ("shared_schema", package))
    assert _violations(_sources(package), others) == []


def test_the_simulated_world_never_imports_the_fault_layer_or_the_emulators() -> None:
    assert _violations(_sources("sim_devices", "world"), ("sim_devices.faults", "sim_devices.emulators")) == []


def test_only_the_cli_loads_the_command_modules() -> None:
    cli = ROOT / "sarcoscan" / "cli.py"
    assert any(_within(i.module, "sarcoscan.commands") for i in imports_of(cli)), \
        "sarcoscan/cli.py no longer loads sarcoscan.commands: this test no longer checks the right file"
    files = [f for f in _sources("sarcoscan") if f != cli]
    assert _violations(files, ("sarcoscan.commands",)) == []
