"""Production code never imports the test helpers (src/sbip/testing.py)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_production_code_does_not_import_sbip_testing():
    sources = [*(ROOT / "src" / "sbip").rglob("*.py")]
    for service in (ROOT / "services").iterdir():
        sources += [p for p in service.glob("sbip_*/**/*.py")]
    offenders = []
    for path in sources:
        if path.name == "testing.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            if any(n == "sbip.testing" for n in names):
                offenders.append(str(path.relative_to(ROOT)))
    assert sources and not offenders, offenders
