"""Remove from a built venv what no service loads at run time, before an image copies it.

Usage:
    prune-venv.py robots CONFIG_DIR        print the robot descriptions the configs name
    prune-venv.py prune VENV ROBOTS_FILE   delete the rest

``prune`` removes the C++ development files that the cmeel wheels (Pinocchio, Boost, ...)
ship (headers, CMake and pkg-config files, static libraries, docs) and the
example-robot-data descriptions that ROBOTS_FILE (the output of ``robots``) does not list:
about 600 MB of a 1 GB venv. A robot config added later that names another description
needs an image rebuild (the build reads ``config/robots/*.toml``). Standard library only.
"""

from __future__ import annotations

import shutil
import sys
import tomllib
from pathlib import Path

DEV_FILES = ("include", "share/cmake", "share/doc", "share/man", "lib/cmake", "lib/pkgconfig")


def used_descriptions(config_dir: Path) -> list[str]:
    """Top folders of example-robot-data that the robot configs' URDF/SRDF paths name."""
    used = set()
    for path in sorted((config_dir / "robots").glob("*.toml")):
        with path.open("rb") as f:
            robot = tomllib.load(f).get("robot", {})
        for key in ("urdf", "srdf"):
            if robot.get(key):
                used.add(Path(robot[key]).parts[0])
    return sorted(used)


def _size(p: Path) -> int:
    if p.is_dir() and not p.is_symlink():
        return sum(f.lstat().st_size for f in p.rglob("*") if f.is_file())
    return p.lstat().st_size


def _remove(p: Path) -> int:
    if not (p.exists() or p.is_symlink()):
        return 0
    size = _size(p)
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    else:
        p.unlink()
    return size


def prune(venv: Path, keep_robots: list[str]) -> int:
    """Delete the unused files of ``venv``; return the bytes freed."""
    freed = 0
    for prefix in venv.glob("lib/python3*/site-packages/cmeel.prefix"):
        for rel in DEV_FILES:
            freed += _remove(prefix / rel)
        for lib in list(prefix.glob("lib/*.a")):
            freed += _remove(lib)
        robots = prefix / "share" / "example-robot-data" / "robots"
        if robots.is_dir():
            missing = set(keep_robots) - {p.name for p in robots.iterdir()}
            if missing:
                raise SystemExit(f"prune-venv: robot descriptions not installed: {sorted(missing)}")
            for p in sorted(robots.iterdir()):
                if p.name not in keep_robots:
                    freed += _remove(p)
    return freed


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "robots":
        print("\n".join(used_descriptions(Path(argv[1]))))
        return 0
    if len(argv) == 3 and argv[0] == "prune":
        keep = Path(argv[2]).read_text().split()
        freed = prune(Path(argv[1]), keep)
        print(f"prune-venv: freed {freed / 1e6:.0f} MB (kept robots: {', '.join(keep)})")
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
