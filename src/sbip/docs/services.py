"""Generate ``docs/services.md`` from the manifests (``sbip.runtime.manifest``).

``python -m sbip.docs.services`` writes it; ``--check`` exits 1 when it is stale (a test
runs the check).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sbip.config.layers import resolve
from sbip.docs.generated import write_or_check
from sbip.runtime.manifest import (
    BUILTIN,
    Manifest,
    Port,
    manifest_path,
    service_manifest,
    stack_services,
)

DOC = Path(__file__).resolve().parents[3] / "docs" / "services.md"

_FORMAT = """## The manifest format

One TOML file per process: `services/<name>/manifest.toml` for a service (installed as
`sbip/_data/manifests/<name>.toml`: add the line to `[tool.setuptools.data-files]` or the
package-data table of `pyproject.toml`), `src/sbip/manifests/<name>.toml` for the
runtime's own identities. Every field but `name` is optional.

| field | meaning |
|---|---|
| `name` | the process's name: its status key `<name>/status`, liveliness `alive/<name>` |
| `rate` | config key of its tick rate [Hz] (`rates.control_hz`) |
| `params` | its config section (docs/configuration.md) |
| `port` | a stack service: listens on `bus.base_port + port` and connects to the others' (unique) |
| `role` | `backend` (the robot: started last, the clock), `controller` (started after the recorder, in port order), `recorder` (started first, stopped last) |
| `status` | false: writes no `<name>/status` |
| `liveliness` | false: announces no liveliness token |
| `[[inputs]]` | keys it subscribes to |
| `[[outputs]]` | keys it publishes (besides its status) |

An input or output:

| field | meaning |
|---|---|
| `key` | relative to the stack namespace; `**` allowed |
| `type` | message type: `schemas/<type>.json` |
| `rate` | config key of the producer's rate [Hz] |
| `latency` | config key of the lockstep latency: the node waits for the output due by the rule of `sbip.runtime.due` and regress feeds it; absent: the tick trigger (`robot/state`) or an asynchronous input |
| `required` | false: read only in some configurations |
| `when` | table of config values under which it is read (`{ "planner.kind" = "soft" }`) |

Readers: the node (`ServiceNode.add_manifest_inputs`), the launcher (`sbip up`: which
services, their order and ports), regress (the inputs a service is fed), the access rules
of a secured stack (`sbip.runtime.security`), this page, and the tests
(`tests/test_manifest.py`: a real stack run publishes and subscribes exactly what is
declared; `tests/faults/test_access.py`: the same under access control).
"""


def _port_text(port: Port, manifest: Manifest) -> str:
    parts = [f"`{port.key}`"]
    if port.type:
        parts.append(f"({port.type})")
    if port.rate:
        parts.append(f"@ `{port.rate}`")
    if port.latency:
        parts.append(f"latency `{port.latency}`")
    if port.when:
        parts.append("when " + ", ".join(f"{k} = {v}" for k, v in port.when))
    elif not port.required:
        parts.append("optional")
    return " ".join(parts)


def _node(name: str) -> str:
    return name.replace("-", "_")


def render() -> str:
    """The text of docs/services.md."""
    cfg = resolve("anymal_c")
    services = [service_manifest(n) for n in stack_services()]
    out = [
        "# Services",
        "",
        "Generated from the manifests by `python -m sbip.docs.services` (a test fails when "
        "this file is stale). Keys are relative to the stack namespace (`bus.namespace`); "
        "rates are config keys, with their value in `config/stack.toml`.",
        "",
        "| service | port | role | rate | config | inputs | outputs |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in services:
        rate = f"`{m.rate}` ({1.0 / m.period(cfg):g} Hz)" if m.rate else ""
        inputs = "<br>".join(_port_text(p, m) for p in m.inputs)
        outputs = "<br>".join(_port_text(p, m) for p in m.outputs)
        params = f"[{m.params}]" if m.params else ""
        out.append(
            f"| {m.name} | +{m.port} | {m.role or ''} | {rate} | {params} | {inputs} | {outputs} |"
        )
    others = [service_manifest(n) for n in BUILTIN if n not in stack_services()]
    out += [
        "",
        "Identities of the runtime's tools (no port: they connect to the stack's services):",
        "",
    ]
    for m in others:
        reads = ", ".join(f"`{k}`" for k in m.reads) or "nothing"
        writes = ", ".join(f"`{k}`" for k in m.writes) or "nothing"
        path = manifest_path(m.name).relative_to(DOC.parents[1])
        out.append(f"- **{m.name}** (`{path}`): reads {reads}; writes {writes}")
    out += ["", "## Data flow", "", "```mermaid", "flowchart LR"]
    for m in services:
        hz = f"<br>{1.0 / m.period(cfg):g} Hz" if m.rate else ""
        out.append(f'    {_node(m.name)}["{m.name}{hz}"]')
    out.append('    operator(["operator"])')
    producers = {p.key: m.name for m in services for p in m.outputs}
    producers["operator/cmd_vel"] = "operator"
    for m in services:
        for p in m.inputs:
            if p.key == "**":
                continue
            source = producers.get(p.key) or p.key.split("/")[0]
            label = p.key + (f" ({p.latency})" if p.latency else "")
            arrow = "-->" if p.required else "-.->"
            out.append(f"    {_node(source)} {arrow}|{label}| {_node(m.name)}")
    recorder = [m for m in services if m.role == "recorder"]
    if recorder:
        out.append(f"    all((every key)) --> {_node(recorder[0].name)}")
    out += ["```", "", "Dashed: inputs read in some configurations only.", "", _FORMAT]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the file is stale")
    args = parser.parse_args(argv)
    return write_or_check({DOC: render()}, "python -m sbip.docs.services", args.check)


if __name__ == "__main__":
    sys.exit(main())
