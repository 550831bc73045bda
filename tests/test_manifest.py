"""The manifests (services/*/manifest.toml, src/sbip/manifests/*.toml): the one source of
each service's contract, read by the node, the launcher, regress, the access rules and
docs/services.md. tests/test_stack.py checks a real run against them (published and
subscribed keys from the services' final status)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from sbip.config.layers import resolve
from sbip.docs.services import main as manifest_doc_main
from sbip.regress.offline import load_target
from sbip.runtime.bus import bus_settings, service_endpoint
from sbip.runtime.launcher import controllers, stack_commands
from sbip.runtime.manifest import ManifestError, load_manifest, service_manifest, stack_services
from sbip.runtime.messages import KEY_TYPES, load_schema


def test_stack_services_ports_and_start_order():
    assert stack_services() == ("sim", "estimator", "planner", "wbc", "recorder", "state")
    cfg = resolve("anymal_c")
    assert controllers(cfg) == ("estimator", "planner", "wbc")
    on_estimate = resolve("anymal_c", overrides={"state": {"source": "estimate"}})
    assert controllers(on_estimate) == ("state", "estimator", "planner", "wbc")
    base = cfg["bus"]["base_port"]
    ports = [int(service_endpoint(cfg["bus"], s).rsplit(":", 1)[1]) for s in stack_services()]
    assert ports == [base + i for i in range(6)]
    wbc = bus_settings(cfg["bus"], "wbc")
    assert wbc.listen == (service_endpoint(cfg["bus"], "wbc"),)
    assert len(wbc.connect) == 5
    commands = stack_commands(cfg, [], "run.mcap")
    assert list(commands) == ["recorder", *controllers(cfg), "sim"]
    commands = stack_commands(on_estimate, [], "run.mcap")
    assert list(commands) == ["recorder", "state", "estimator", "planner", "wbc", "sim"]


def test_declared_types_are_the_keys_types_and_have_schemas():
    for name in stack_services():
        for port in (*service_manifest(name).inputs, *service_manifest(name).outputs):
            if port.key == "**":
                continue
            assert port.type is not None, (name, port.key)
            if port.key in KEY_TYPES:
                assert port.type == KEY_TYPES[port.key], (name, port.key)
            assert load_schema(port.type).name == port.type


@pytest.mark.parametrize("kind", ["soft", "rigid"])
def test_regress_feeds_what_the_node_declares(kind):
    cfg = resolve("anymal_c", overrides={"planner": {"kind": kind}, "wbc": {"kind": kind}})
    plan = (0.01, cfg["latency"]["plan"])
    terrain = (0.005, cfg["latency"]["terrain"])
    expected = {
        "wbc": {"planner/plan": plan, "estimator/terrain": terrain},
        "estimator": {"planner/plan": plan},
        "planner": {"estimator/terrain": terrain} if kind == "soft" else {},
    }
    for service, inputs in expected.items():
        manifest = service_manifest(service)
        assert manifest.lockstep_inputs(cfg) == inputs, service
        target = load_target(service, cfg)
        assert target.inputs == inputs, service
        assert target.outputs == manifest.output_keys
        assert target.period == manifest.period(cfg)


@pytest.mark.parametrize(
    "text, message",
    [
        ('name = "x"\nports = 1\n', "unknown field(s) ['ports']"),
        ('name = "x"\nrole = "boss"\n', "role 'boss' is not one of"),
        ('name = "x"\nport = -1\n', "port must be an integer offset"),
        ('name = "x"\n[[inputs]]\nkey = "a"\nlatncy = "latency.plan"\n', "['latncy']"),
        ('name = "x"\n[[inputs]]\nkey = "a"\nwhen = "soft"\n', "'when' must be a table"),
    ],
)
def test_bad_manifest_is_refused(tmp_path: Path, text: str, message: str):
    path = tmp_path / "manifest.toml"
    path.write_text(text)
    with pytest.raises(ManifestError, match=re.escape(message)):
        load_manifest(path)


def test_services_reference_is_fresh():
    assert manifest_doc_main(["--check"]) == 0, "run: python -m sbip.docs.services"
