"""The code's shape a reader relies on (issue 15): src/sbip holds subpackages by concern, and
no module or function outgrows what a reader can hold in their head."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SBIP = ROOT / "src" / "sbip"
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80
# The package's top level: its entry points, data paths and the tests' helpers; every
# other module lives in the subpackage of its concern.
TOP_LEVEL = {"__init__.py", "__main__.py", "paths.py", "testing.py"}


def _production_sources() -> list[Path]:
    sources = [*SBIP.rglob("*.py"), *(ROOT / "tools").glob("*.py")]
    for service in sorted((ROOT / "services").iterdir()):
        sources += service.glob("sbip_*/**/*.py")
    return sorted(sources)


def test_src_sbip_top_level_holds_only_entry_points_paths_and_test_helpers():
    assert {p.name for p in SBIP.glob("*.py")} == TOP_LEVEL
    packages = [p for p in SBIP.iterdir() if p.is_dir() and (p / "__init__.py").exists()]
    assert len(packages) >= 8
    for pkg in packages:
        doc = ast.get_docstring(ast.parse((pkg / "__init__.py").read_text()))
        assert doc, f"{pkg.relative_to(ROOT)}/__init__.py says nothing of what it holds"


def test_no_module_or_function_is_too_long_to_read():
    sources = _production_sources()
    assert len(sources) > 100
    long_modules, long_functions = [], []
    for path in sources:
        text = path.read_text()
        name = str(path.relative_to(ROOT))
        if text.count("\n") > MAX_MODULE_LINES:
            long_modules.append(f"{name}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long_functions.append(f"{name}:{node.lineno} {node.name}: {lines} lines")
    assert not long_modules, long_modules
    assert not long_functions, long_functions
