"""The dependency rule of docs/conventions.md, checked on the import statements."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

pytestmark = pytest.mark.untimed

ROOT = Path(__file__).resolve().parents[1]


def imported_packages(package: str) -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for path in (ROOT / package).rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        names: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module)
        found[str(path.relative_to(ROOT))] = names
    return found


@pytest.mark.parametrize(
    ("package", "forbidden"),
    [("sim_link", ("vehicle", "groundstation")), ("vehicle", ("groundstation",))],
)
def test_forbidden_imports(package: str, forbidden: tuple[str, ...]) -> None:
    offenders = {
        path: sorted(n for n in names if n.split(".")[0] in forbidden)
        for path, names in imported_packages(package).items()
    }
    assert not {path: names for path, names in offenders.items() if names}


def test_groundstation_imports_only_the_vehicle_interface() -> None:
    for path, names in imported_packages("groundstation").items():
        vehicle_modules = {n for n in names if n.split(".")[0] == "vehicle"}
        assert vehicle_modules <= {"vehicle.interface"}, path


def test_pure_cores_open_no_sockets_and_read_no_clocks() -> None:
    cores = [
        *(ROOT / "sim_link" / "physics").glob("*.py"),
        ROOT / "sim_link" / "autopilot" / "controller.py",
        ROOT / "sim_link" / "autopilot" / "px4.py",
        ROOT / "sim_link" / "autopilot" / "vehicle_sim.py",
    ]
    for path in cores:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                modules = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else [node.module or ""]
                )
                for module in modules:
                    assert module.split(".")[0] not in {"socket", "time", "asyncio", "selectors"}, (
                        f"{path.name} imports {module}"
                    )


@pytest.mark.parametrize(
    ("library", "allowed"),
    [("mavsdk", {"vehicle/autopilot.py"}), ("rerun", {"groundstation/viz/rerun_sink.py"})],
)
def test_one_module_owns_each_edge_library(library: str, allowed: set[str]) -> None:
    importers = set()
    for package in ("sim_link", "vehicle", "groundstation"):
        for path, names in imported_packages(package).items():
            if any(n.split(".")[0] == library for n in names):
                importers.add(path)
    assert importers == allowed
