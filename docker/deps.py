"""Print the third-party requirements of one image target, read from the pyproject files.

The images install dependencies before the project's own source (so a code change does
not reinstall numpy), and each image only what its service declares: the requirement
lists come from the same ``pyproject.toml`` files that ``pip install -e`` reads, so the
Dockerfile cannot drift from them.

Usage: ``python3 deps.py ROOT TARGET`` where TARGET is ``runtime`` (the shared runtime:
what the recorder needs), ``model`` (runtime + the ``model`` extra: Pinocchio and the
robot descriptions), a service (``sim``, ``estimator``, ``planner``, ``wbc``,
``recorder``), ``wheelhouse`` (everything any image needs) or ``build`` (the build
backends of the project's own packages).
One requirement per line. Standard library only (it runs in the bare base image).
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

SERVICES = ("sim", "estimator", "planner", "wbc")
# A requirement naming the shared runtime package, with optional extras: sbip[model].
_SBIP = re.compile(r"^sbip\s*(\[(?P<extras>[^\]]*)\])?\s*(?P<rest>.*)$")


def _project(path: Path) -> dict:
    with path.open("rb") as f:
        return tomllib.load(f)["project"]


def runtime_requirements(root: Path, extras: tuple[str, ...] = ()) -> list[str]:
    """The root package's dependencies plus those of the given extras."""
    project = _project(root / "pyproject.toml")
    reqs = list(project.get("dependencies", []))
    optional = project.get("optional-dependencies", {})
    for extra in extras:
        if extra not in optional:
            raise SystemExit(f"deps.py: the root pyproject has no extra {extra!r}")
        reqs += optional[extra]
    return reqs


def service_requirements(root: Path, service: str) -> list[str]:
    """A service's third-party requirements, with ``sbip[extras]`` expanded."""
    if service == "recorder":  # built into the runtime, no package of its own
        return runtime_requirements(root)
    reqs: list[str] = []
    for req in _project(root / "services" / service / "pyproject.toml").get("dependencies", []):
        match = _SBIP.match(req.strip())
        if match:
            extras = tuple(e.strip() for e in (match["extras"] or "").split(",") if e.strip())
            reqs += runtime_requirements(root, extras)
        else:
            reqs.append(req)
    return reqs


def build_backends(root: Path) -> list[str]:
    """``build-system.requires`` of every package (to build them without an index)."""
    out: list[str] = []
    for path in [
        root / "pyproject.toml",
        *(root / "services" / s / "pyproject.toml" for s in SERVICES),
    ]:
        with path.open("rb") as f:
            out += tomllib.load(f).get("build-system", {}).get("requires", [])
    return out


def requirements(root: Path, target: str) -> list[str]:
    """Requirements of ``target`` (see the module docstring), without duplicates."""
    if target == "runtime":
        reqs = runtime_requirements(root)
    elif target == "model":
        reqs = runtime_requirements(root, ("model",))
    elif target == "wheelhouse":
        reqs = [r for s in SERVICES for r in service_requirements(root, s)]
    elif target == "build":
        reqs = build_backends(root)
    elif target in (*SERVICES, "recorder"):
        reqs = service_requirements(root, target)
    else:
        raise SystemExit(
            f"deps.py: unknown target {target!r}; use runtime, model, wheelhouse, build, "
            + ", ".join((*SERVICES, "recorder"))
        )
    return list(dict.fromkeys(r.strip() for r in reqs))


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    print("\n".join(requirements(Path(argv[0]), argv[1])))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
