"""Where the project's data files are: config, schemas, example-robot-data URDFs."""

from __future__ import annotations

import os
import sys
from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent


def data_dir(name: str) -> Path:
    """Return the folder of the project data ``name`` ("config" or "schemas").

    Looks in ``$SBIP_DATA_DIR``, in the installed package (``sbip/_data``), then in the
    source checkout (two levels above this file), so editable and wheel installs both work.
    """
    candidates = []
    if os.environ.get("SBIP_DATA_DIR"):
        candidates.append(Path(os.environ["SBIP_DATA_DIR"]) / name)
    candidates.append(_PACKAGE_DIR / "_data" / name)
    candidates.append(_PACKAGE_DIR.parent.parent / name)
    for path in candidates:
        if path.is_dir():
            return path
    raise FileNotFoundError(
        f"project data folder {name!r} not found; looked in: "
        + ", ".join(str(p) for p in candidates)
        + ". Set SBIP_DATA_DIR to the repository root."
    )


def robots_share_dir() -> Path:
    """Return example-robot-data's ``robots`` folder (6.x ships no Python loader)."""
    for prefix in [Path(sys.prefix), *(Path(p) for p in sys.path if p)]:
        for candidate in (
            prefix / "cmeel.prefix" / "share" / "example-robot-data" / "robots",
            prefix
            / "lib"
            / f"python{sys.version_info.major}.{sys.version_info.minor}"
            / "site-packages"
            / "cmeel.prefix"
            / "share"
            / "example-robot-data"
            / "robots",
            prefix / "share" / "example-robot-data" / "robots",
        ):
            if candidate.is_dir():
                return candidate
    raise FileNotFoundError("example-robot-data is not installed: pip install example-robot-data")
