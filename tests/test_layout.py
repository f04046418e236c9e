"""Imports run one way, as docs/design.md draws them: a module may import only the packages upstream of it."""

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "snowlane"
ALLOWED = {
    "contract": set(),
    "seeds": set(),
    "agents": {"contract", "seeds"},
    "perception": {"contract"},
    "sim": {"contract", "perception", "agents", "seeds"},
    "real": {"contract"},
    "hil": {"contract", "sim", "real", "agents", "perception", "logs", "seeds"},
    "logs": {"contract", "agents"},
    "eval": {"contract", "sim", "agents", "perception", "logs", "seeds"},
    "transfer": {"contract", "sim", "agents", "perception", "logs", "seeds"},
    "experiment": {"contract", "sim", "real", "agents", "perception", "logs", "seeds", "hil", "eval", "transfer"},
}
"""Package -> the snowlane packages it may import (the package root and plotting.py are allowed everywhere)."""


def snowlane_imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
            [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
        for n in names:
            parts = n.split(".")
            if parts[0] == "snowlane":
                out.add(parts[1] if len(parts) > 1 else "")
    return out


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_each_package_imports_only_what_lies_upstream(package):
    files = sorted((SRC / package).rglob("*.py")) if (SRC / package).is_dir() else [SRC / f"{package}.py"]
    assert files
    for f in files:
        wrong = snowlane_imports(f) - ALLOWED[package] - {package, "", "plotting"}
        assert not wrong, f"{f.relative_to(SRC)} imports {sorted(wrong)}"


def test_the_checker_sees_imports_inside_functions(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from snowlane.sim.env import LaneKeepingEnv\n")
    assert snowlane_imports(f) == {"sim"}
