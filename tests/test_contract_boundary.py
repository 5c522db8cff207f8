"""The drive contract's boundary: the tuner uses only ``drive_emulator.contract`` (``servo-tune demo``
aside, which starts an emulator), and the contract uses only the standard library, numpy, scipy and
python-can, so a host runs without numba or the firmware."""

from __future__ import annotations

import ast
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

from conftest import ROOT

CONTRACT = "drive_emulator.contract"
CONTRACT_DEPENDENCIES = {"numpy", "scipy", "can"}
DEMO = ("tuner_host/cli.py", "cmd_demo")  # the one place the tuner may start an emulator
# Named by the issue; any drive_emulator module outside the contract counts too.
EMULATOR_MODULES = (
    "numba",
    "drive_emulator.firmware",
    "drive_emulator.kernel",
    "drive_emulator.node",
    "drive_emulator.params",
    "drive_emulator.object_dictionary",
    "drive_emulator.emulator",
    "drive_emulator.simulate",
)


def _imports(path: Path) -> Iterator[tuple[int, str, str]]:
    """Each import in `path` as (line, outermost enclosing function or "", absolute module name).

    ``from X import a, b`` yields ``X.a`` and ``X.b`` (a name may be a module); relative imports are
    resolved against the module's package.
    """
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])

    def visit(node: ast.AST, function: str) -> Iterator[tuple[int, str, str]]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                yield from ((child.lineno, function, alias.name) for alias in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    parent = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join([*parent, *([base] if base else [])])
                yield from ((child.lineno, function, f"{base}.{alias.name}") for alias in child.names)
            else:
                is_function = isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
                yield from visit(child, function or (child.name if is_function else ""))

    yield from visit(ast.parse(path.read_text(), str(path)), "")


def _in_package(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def test_tuner_cli_and_session_load_neither_numba_nor_the_firmware() -> None:
    loaded = subprocess.run(
        [sys.executable, "-c", "import sys, tuner_host.cli, tuner_host.session; print(*sys.modules)"],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    ).stdout.split()
    assert "tuner_host.session" in loaded and "drive_emulator.contract.bus" in loaded
    assert [m for m in EMULATOR_MODULES if m in loaded] == []
    # the package itself comes with its contract subpackage; it imports no other module of the drive
    outside = [m for m in loaded if _in_package(m, "drive_emulator") and not _in_package(m, CONTRACT)]
    assert outside == ["drive_emulator"]


def test_tuner_modules_import_only_the_contract_of_drive_emulator() -> None:
    found = [
        (path.relative_to(ROOT).as_posix(), line, function, module)
        for path in sorted((ROOT / "tuner_host").rglob("*.py"))
        for line, function, module in _imports(path)
    ]
    # the check sees the imports: the demo's emulator import is among them
    assert ("tuner_host/cli.py", "cmd_demo", "drive_emulator.emulator.DriveEmulator") in {
        (path, function, module) for path, _, function, module in found
    }
    wrong = [
        f"{path}:{line} imports {module}"
        for path, line, function, module in found
        if (
            _in_package(module, "numba")
            or (_in_package(module, "drive_emulator") and not _in_package(module, CONTRACT))
        )
        and (path, function) != DEMO
    ]
    assert wrong == []


def test_contract_imports_only_stdlib_numpy_scipy_can() -> None:
    allowed = sys.stdlib_module_names | CONTRACT_DEPENDENCIES
    wrong = [
        f"{path.relative_to(ROOT)}:{line} imports {module}"
        for path in sorted((ROOT / "drive_emulator" / "contract").rglob("*.py"))
        for line, _, module in _imports(path)
        if not _in_package(module, CONTRACT) and module.split(".")[0] not in allowed
    ]
    assert wrong == []
