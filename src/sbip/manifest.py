"""Service manifests: what each process of a stack reads and writes on the bus.

A manifest is a small TOML file, ``services/<name>/manifest.toml`` for the services and
``src/sbip/manifests/<name>.toml`` for the runtime's own identities (recorder, read-only
tools, operator, replay, the Foxglove bridge)::

    name = "wbc"
    rate = "rates.control_hz"      # optional: the config key of its tick rate
    [[inputs]]
    key = "robot/state"            # relative to the stack namespace; ** allowed
    required = false               # optional (default true): read only in some configs
    [[outputs]]
    key = "robot/command"
    rate = "rates.control_hz"      # optional

Every process also writes ``<name>/status`` unless ``status = false``, and declares its
liveliness token ``alive/<name>`` unless ``liveliness = false``. The access rules of a secured stack
(``sbip.security``) are generated from these declarations; a test checks them against
the keys the running services really subscribe to and publish.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent

# Processes whose manifest ships with the runtime, not with a service package.
BUILTIN = ("recorder", "observer", "operator", "replay", "foxglove")


class ManifestError(ValueError):
    """A manifest is missing or malformed."""


@dataclass(frozen=True)
class Port:
    """One declared input or output key."""

    key: str
    rate: str | None = None
    required: bool = True


@dataclass(frozen=True)
class Manifest:
    """The bus contract of one process (one identity of a secured stack)."""

    name: str
    inputs: tuple[Port, ...]
    outputs: tuple[Port, ...]
    rate: str | None = None
    status: bool = True
    liveliness: bool = True

    @property
    def reads(self) -> tuple[str, ...]:
        """Keys it may subscribe to (relative to the namespace)."""
        return tuple(p.key for p in self.inputs)

    @property
    def writes(self) -> tuple[str, ...]:
        """Keys it may publish, its own status included."""
        own = (f"{self.name}/status",) if self.status else ()
        return tuple(p.key for p in self.outputs) + own

    def renamed(self, name: str) -> Manifest:
        """The same contract under another name (a backend announcing its own name)."""
        return Manifest(name, self.inputs, self.outputs, self.rate, self.status, self.liveliness)


def _ports(raw: object, path: Path, what: str) -> tuple[Port, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ManifestError(f"{path}: [[{what}]] must be an array of tables")
    ports = []
    for entry in raw:
        if not isinstance(entry, dict) or not isinstance(entry.get("key"), str):
            raise ManifestError(f"{path}: every [[{what}]] entry needs a string 'key'")
        unknown = set(entry) - {"key", "rate", "required"}
        if unknown:
            raise ManifestError(f"{path}: unknown [[{what}]] field(s) {sorted(unknown)}")
        key = entry["key"]
        if not key or key.startswith("/") or key.endswith("/"):
            raise ManifestError(f"{path}: bad key {key!r} (relative, no leading or trailing /)")
        ports.append(Port(key, entry.get("rate"), bool(entry.get("required", True))))
    return tuple(ports)


def load_manifest(path: Path) -> Manifest:
    """Read and check one manifest file."""
    try:
        with path.open("rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise ManifestError(f"manifest not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ManifestError(f"{path}: not valid TOML: {exc}") from exc
    unknown = set(raw) - {"name", "rate", "status", "liveliness", "inputs", "outputs"}
    if unknown:
        raise ManifestError(f"{path}: unknown field(s) {sorted(unknown)}")
    name = raw.get("name")
    if not isinstance(name, str) or not name or "/" in name:
        raise ManifestError(f"{path}: 'name' must be a plain service name")
    return Manifest(
        name=name,
        inputs=_ports(raw.get("inputs"), path, "inputs"),
        outputs=_ports(raw.get("outputs"), path, "outputs"),
        rate=raw.get("rate"),
        status=bool(raw.get("status", True)),
        liveliness=bool(raw.get("liveliness", True)),
    )


def manifest_path(name: str) -> Path:
    """Where the manifest of ``name`` is: the runtime's own, ``$SBIP_DATA_DIR/services``,
    the installed package's copy (``sbip/_data/manifests``), or the source checkout."""
    candidates = [_PACKAGE_DIR / "manifests" / f"{name}.toml"]
    if os.environ.get("SBIP_DATA_DIR"):
        candidates.append(Path(os.environ["SBIP_DATA_DIR"]) / "services" / name / "manifest.toml")
    candidates.append(_PACKAGE_DIR / "_data" / "manifests" / f"{name}.toml")
    candidates.append(_PACKAGE_DIR.parent.parent / "services" / name / "manifest.toml")
    for path in candidates:
        if path.is_file():
            return path
    raise ManifestError(
        f"no manifest for {name!r}; looked in: " + ", ".join(str(p) for p in candidates)
    )


def service_manifest(name: str) -> Manifest:
    """The manifest of service or built-in identity ``name``."""
    manifest = load_manifest(manifest_path(name))
    if manifest.name != name:
        raise ManifestError(f"{manifest_path(name)}: name {manifest.name!r} is not {name!r}")
    return manifest


def stack_manifests(backend_service: str = "sim") -> dict[str, Manifest]:
    """Every identity of a stack: the backend (the ``sim`` contract under the name it
    announces), the controllers, the recorder and the tools' identities."""
    out = {backend_service: service_manifest("sim").renamed(backend_service)}
    for name in ("estimator", "planner", "wbc", *BUILTIN):
        out[name] = service_manifest(name)
    return out


def producer_of(key: str, backend_service: str = "sim") -> str | None:
    """The service of a stack whose manifest declares ``key`` as an output (None: none)."""
    for name, manifest in stack_manifests(backend_service).items():
        if name in BUILTIN:
            continue
        if key in (p.key for p in manifest.outputs):
            return name
    return None
