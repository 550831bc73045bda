"""Service manifests: each process's contract on the bus, in one small file.

A manifest is a TOML file, ``services/<name>/manifest.toml`` for the services and
``src/sbip/manifests/<name>.toml`` for the runtime's own identities (recorder, read-only
tools, operator, replay, the Foxglove bridge); docs/services.md documents the format and is
generated from them (``python -m sbip.docs.services``)::

    name = "wbc"
    rate = "rates.control_hz"      # optional: the config key of its tick rate [Hz]
    params = "wbc"                 # optional: its config section (docs/configuration.md)
    port = 3                       # optional: a stack service, listening on bus.base_port + 3
    role = "controller"            # optional: backend | controller | state | recorder (sbip up)
    [[inputs]]
    key = "planner/plan"           # relative to the stack namespace; ** allowed
    type = "plan"                  # optional: message type (schemas/<type>.json)
    rate = "rates.mpc_hz"          # optional: config key of its producer's rate [Hz]
    latency = "latency.plan"       # optional: lockstep input, used this late (sbip.runtime.due)
    required = false               # optional (default true): read only in some configs
    when = { "planner.kind" = "soft" }  # optional: read only when these config values hold
    [[outputs]]
    key = "robot/command"
    type = "robot_command"
    rate = "rates.control_hz"      # optional

The node declares its lockstep inputs from it (``ServiceNode.add_manifest_inputs``), the
launcher starts the services with a ``role`` in ``port`` order and gives each its
endpoint, regress feeds the inputs it declares, and the access rules of a secured stack
(``sbip.runtime.security``) allow each process exactly its keys. Every process also writes
``<name>/status`` unless ``status = false``, and declares its liveliness token
``alive/<name>`` unless ``liveliness = false``. Tests check the declarations against what
the running services really subscribe to and publish.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

_PACKAGE_DIR = Path(__file__).resolve().parents[1]  # the sbip package

# Processes whose manifest ships with the runtime, not with a service package.
BUILTIN = ("recorder", "observer", "operator", "replay", "foxglove")


class ManifestError(ValueError):
    """A manifest is missing or malformed."""


ROLES = ("backend", "controller", "state", "recorder")
_PORT_FIELDS = {"key", "type", "rate", "latency", "required", "when"}
_FIELDS = {"name", "rate", "params", "port", "role", "status", "liveliness", "inputs", "outputs"}


def cfg_value(cfg: dict[str, Any], dotted: str) -> Any:
    """The value of config key ``section.key`` (ManifestError if there is none)."""
    value: Any = cfg
    for part in dotted.split("."):
        if not isinstance(value, dict) or part not in value:
            raise ManifestError(f"manifest names config key {dotted!r}, which is not set")
        value = value[part]
    return value


@dataclass(frozen=True)
class Port:
    """One declared input or output key."""

    key: str
    rate: str | None = None
    required: bool = True
    type: str | None = None
    latency: str | None = None
    when: tuple[tuple[str, Any], ...] = ()

    def active(self, cfg: dict[str, Any]) -> bool:
        """Whether this configuration reads it (its ``when`` conditions hold)."""
        return all(cfg_value(cfg, k) == v for k, v in self.when)


@dataclass(frozen=True)
class Manifest:
    """The bus contract of one process (one identity of a secured stack)."""

    name: str
    inputs: tuple[Port, ...]
    outputs: tuple[Port, ...]
    rate: str | None = None
    status: bool = True
    liveliness: bool = True
    params: str | None = None
    port: int | None = None
    role: str | None = None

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
        return dataclasses.replace(self, name=name)

    def period(self, cfg: dict[str, Any]) -> float:
        """Its tick period [s] in ``cfg``."""
        if self.rate is None:
            raise ManifestError(f"{self.name}: the manifest declares no rate")
        return 1.0 / float(cfg_value(cfg, self.rate))

    def lockstep_inputs(self, cfg: dict[str, Any]) -> dict[str, tuple[float, float]]:
        """The inputs taken by the due-input rule in ``cfg``: key -> (producer period [s],
        latency [s])."""
        out = {}
        for p in self.inputs:
            if p.latency is None or not p.active(cfg):
                continue
            if p.rate is None:
                raise ManifestError(f"{self.name}: input {p.key} has a latency but no rate")
            out[p.key] = (1.0 / float(cfg_value(cfg, p.rate)), float(cfg_value(cfg, p.latency)))
        return out

    @property
    def output_keys(self) -> tuple[str, ...]:
        return tuple(p.key for p in self.outputs)


def _ports(raw: object, path: Path, what: str) -> tuple[Port, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ManifestError(f"{path}: [[{what}]] must be an array of tables")
    ports = []
    for entry in raw:
        if not isinstance(entry, dict) or not isinstance(entry.get("key"), str):
            raise ManifestError(f"{path}: every [[{what}]] entry needs a string 'key'")
        unknown = set(entry) - _PORT_FIELDS
        if unknown:
            raise ManifestError(f"{path}: unknown [[{what}]] field(s) {sorted(unknown)}")
        key = entry["key"]
        if not key or key.startswith("/") or key.endswith("/"):
            raise ManifestError(f"{path}: bad key {key!r} (relative, no leading or trailing /)")
        when = entry.get("when", {})
        if not isinstance(when, dict):
            raise ManifestError(f"{path}: {key}: 'when' must be a table of config values")
        ports.append(
            Port(
                key,
                entry.get("rate"),
                bool(entry.get("required", True)),
                entry.get("type"),
                entry.get("latency"),
                tuple(sorted(when.items())),
            )
        )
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
    unknown = set(raw) - _FIELDS
    if unknown:
        raise ManifestError(f"{path}: unknown field(s) {sorted(unknown)}")
    name = raw.get("name")
    if not isinstance(name, str) or not name or "/" in name:
        raise ManifestError(f"{path}: 'name' must be a plain service name")
    role = raw.get("role")
    if role is not None and role not in ROLES:
        raise ManifestError(f"{path}: role {role!r} is not one of {ROLES}")
    port = raw.get("port")
    if port is not None and (not isinstance(port, int) or isinstance(port, bool) or port < 0):
        raise ManifestError(f"{path}: port must be an integer offset >= 0, got {port!r}")
    return Manifest(
        name=name,
        inputs=_ports(raw.get("inputs"), path, "inputs"),
        outputs=_ports(raw.get("outputs"), path, "outputs"),
        rate=raw.get("rate"),
        status=bool(raw.get("status", True)),
        liveliness=bool(raw.get("liveliness", True)),
        params=raw.get("params"),
        port=port,
        role=role,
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


def _manifest_dirs() -> list[Path]:
    dirs = [_PACKAGE_DIR / "manifests"]
    if os.environ.get("SBIP_DATA_DIR"):
        dirs.append(Path(os.environ["SBIP_DATA_DIR"]) / "services")
    dirs += [_PACKAGE_DIR / "_data" / "manifests", _PACKAGE_DIR.parent.parent / "services"]
    return dirs


def manifest_names() -> list[str]:
    """Every process with a manifest (services and the runtime's own identities)."""
    names = set()
    for d in _manifest_dirs():
        names.update(p.stem for p in d.glob("*.toml"))
        names.update(p.parent.name for p in d.glob("*/manifest.toml"))
    return sorted(names)


@functools.cache
def stack_services() -> tuple[str, ...]:
    """The services of a stack (a ``port`` in their manifest), in port order: each listens
    on ``bus.base_port + port`` and ``sbip up`` starts them."""
    found = [service_manifest(n) for n in manifest_names()]
    ports = sorted((m.port, m.name) for m in found if m.port is not None)
    taken = [p for p, _ in ports]
    if len(set(taken)) != len(taken):
        raise ManifestError(f"two manifests declare the same port: {ports}")
    return tuple(name for _, name in ports)


def services_with_role(role: str) -> tuple[str, ...]:
    """The stack services of one role, in port order."""
    return tuple(n for n in stack_services() if service_manifest(n).role == role)


def stack_manifests(backend_service: str = "sim") -> dict[str, Manifest]:
    """Every identity of a stack: the backend (the ``sim`` contract under the name it
    announces), the other services, the recorder and the tools' identities."""
    out = {}
    for name in (*stack_services(), *BUILTIN):
        manifest = service_manifest(name)
        if manifest.role == "backend":
            out[backend_service] = manifest.renamed(backend_service)
        else:
            out[name] = manifest
    return out


def producer_of(key: str, backend_service: str = "sim") -> str | None:
    """The service of a stack whose manifest declares ``key`` as an output (None: none)."""
    for name, manifest in stack_manifests(backend_service).items():
        if name in BUILTIN:
            continue
        if key in (p.key for p in manifest.outputs):
            return name
    return None
