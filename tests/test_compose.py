"""The stack in containers: docker-compose.yml against the native launcher, and for real.

The drift tests need no Docker: they read docker-compose.yml (and docker/Dockerfile) and
check that every service runs the command ``sbip up`` would start for it
(``sbip.launcher.stack_commands``), with the same flags, endpoints and config files, that
the health checks look at the same stack, and that Compose starts the recorder first and
stops it last.

The system test builds the images, runs a short scenario with ``up -d``, waits for the
sim to end the run, stops everything with ``down`` and reads the recording. It needs a
Docker engine: ``SBIP_DOCKER=1``, which ``.ci/docker.sh`` sets once one runs (it also
sets ``SBIP_BASE_IMAGE`` and ``SBIP_PIP_NO_INDEX`` for machines without a registry).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import shlex
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from sbip.args import add_common_args, config_from_args
from sbip.cli import _up_parser
from sbip.config import resolve
from sbip.launcher import controllers, forwarded_flags, stack_commands
from sbip.mcap_io import read_messages, read_metadata, recorded_config
from sbip.paths import data_dir

yaml = pytest.importorskip("yaml", reason="PyYAML is in the dev extra: pip install -e '.[dev]'")

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_FILE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "docker" / "Dockerfile"
DOCKER = os.environ.get("SBIP_DOCKER") == "1"
NO_DOCKER = (
    "needs a Docker engine: set SBIP_DOCKER=1 where one runs "
    "(bash .ci/docker.sh installs and starts one if it can, and sets it)"
)

# Keys each service publishes: the recording must hold all of them.
STACK_KEYS = {
    "robot/state",
    "sim/truth",
    "clock",
    "sim/status",
    "robot/command",
    "wbc/status",
    "planner/plan",
    "planner/status",
    "estimator/terrain",
    "estimator/status",
}

_VAR = re.compile(r"\$\$|\$\{(?P<name>\w+)(?:(?P<op>:?-)(?P<default>[^}]*))?\}|\$(?P<bare>\w+)")


def interpolate(text: str, env: dict[str, str]) -> str:
    """Compose's variable substitution: ``${V}``, ``${V:-default}``, ``${V-default}``, ``$$``."""

    def sub(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m["name"] or m["bare"]
        value = env.get(name)
        if m["op"] == ":-" and not value:
            return m["default"]
        if m["op"] == "-" and value is None:
            return m["default"]
        return value or ""

    return _VAR.sub(sub, text)


def load_compose() -> dict:
    with COMPOSE_FILE.open() as f:
        return yaml.safe_load(f)


def service_parser() -> argparse.ArgumentParser:
    """Every flag a stack command can carry (the services' own flags included)."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("service")
    p.add_argument("name")
    add_common_args(p)
    p.add_argument("--record")
    p.add_argument("--expect")
    p.add_argument("--wait-for")
    return p


def parsed(argv: list[str]) -> dict:
    return vars(service_parser().parse_args(argv))


def native(argv: list[str], record: str) -> dict[str, list[str]]:
    """What ``sbip up ARGV --record RECORD`` starts: service -> argv after ``sbip``."""
    parser = _up_parser()
    args = parser.parse_args([*argv, "--record", record])
    flags = forwarded_flags(parser, args, skip={"record", "log_dir", "no_kpi"})
    cmds = stack_commands(config_from_args(args), flags, record)
    # [python, -m, sbip, service, NAME, ...]: what the image's entrypoint `sbip` receives.
    return {name: cmd[3:] for name, cmd in cmds.items()}


# (compose environment, the equivalent `sbip up` flags, recording name)
SCENARIOS = [
    ({}, [], "run.mcap"),
    (
        {
            "SBIP_ROBOT": "solo12",
            "SBIP_ARGS": "--terrain rigid --vx 0.2 --duration 5 --base-port 7550",
            "SBIP_RECORD": "solo.mcap",
        },
        ["--robot", "solo12", "--terrain", "rigid", "--vx", "0.2", "--duration", "5",
         "--base-port", "7550"],
        "solo.mcap",
    ),
]  # fmt: skip


@pytest.mark.parametrize(("env", "argv", "record"), SCENARIOS)
def test_compose_commands_are_the_native_launchers(env, argv, record):
    services = load_compose()["services"]
    expected = native(argv, f"/runs/{record}")
    assert list(services) == list(expected)
    for name, svc in services.items():
        command = shlex.split(interpolate(svc["command"], env))
        assert command[:2] == expected[name][:2], name
        assert parsed(command) == parsed(expected[name]), name


def test_default_compose_run_is_anymal_c_trotting_on_soft_terrain():
    services = load_compose()["services"]
    args = service_parser().parse_args(shlex.split(interpolate(services["sim"]["command"], {})))
    cfg = config_from_args(args)
    assert cfg["robot"]["name"] == "anymal_c"
    assert cfg["terrain"]["name"] == resolve("anymal_c")["terrain"]["name"] == "soft_anymal"
    assert 0 < cfg["terrain"]["kp"] < 1e5  # soft, not rigid
    assert cfg["command"]["vx"] > 0 and cfg["mode"] == "lockstep"
    assert cfg["duration"] > 0


@pytest.mark.parametrize(("env", "argv", "record"), SCENARIOS)
def test_health_checks_look_at_the_same_stack(env, argv, record):
    for name, svc in load_compose()["services"].items():
        check = shlex.split(interpolate(svc["healthcheck"]["test"], env))
        assert check[:2] == ["sbip-healthcheck", name]
        flags = vars(service_parser().parse_args(["service", name, *check[2:]]))
        command = parsed(shlex.split(interpolate(svc["command"], env)))
        # The same scenario and bus flags; the slot names the service (sim: the backend).
        for key in ("name", "record", "expect", "wait_for"):
            command.pop(key)
            flags.pop(key)
        assert flags == command, name


def test_same_endpoints_network_and_config_files_as_native():
    compose = load_compose()
    for name, svc in compose["services"].items():
        # Host networking: the config's loopback endpoints reach the other containers.
        assert svc["network_mode"] == "host", name
        env = svc.get("environment", {})
        # Endpoints come from the flags and config [bus], as for native services.
        assert "SBIP_LISTEN" not in env and "SBIP_CONNECT" not in env, name
        assert interpolate(str(env.get("SBIP_NAMESPACE", "")), {}) == "", name
        assert interpolate(str(env.get("SBIP_NAMESPACE", "")), {"SBIP_NAMESPACE": "a/b"}) == "a/b"
        # The config files are those the native launcher reads, mounted read-only.
        mounts = {}
        for volume in svc["volumes"]:
            src, dst, *mode = interpolate(volume, {}).split(":")
            mounts[dst] = ((COMPOSE_FILE.parent / src).resolve(), mode)
        assert env["SBIP_DATA_DIR"] == "/sbip", name
        assert mounts["/sbip/config"] == (data_dir("config").resolve(), ["ro"]), name
    recorder = compose["services"]["recorder"]
    record_dir = next(v for v in recorder["volumes"] if v.endswith(":/runs"))
    assert interpolate(record_dir, {}) == "./runs:/runs"
    assert interpolate(record_dir, {"SBIP_RUNS": "/data"}) == "/data:/runs"


def _grace_s(text: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m)", text)
    assert m, text
    return float(m[1]) * {"ms": 1e-3, "s": 1.0, "m": 60.0}[m[2]]


def test_start_and_stop_order():
    """Compose starts a service after its dependencies and stops it before them: the
    recorder must start first and stop last (it records the others' final status), the
    sim (the clock) start last, once every other service is healthy."""
    services = load_compose()["services"]
    deps = {name: svc.get("depends_on", {}) for name, svc in services.items()}
    assert deps["recorder"] == {}
    stack = controllers(resolve("anymal_c"))  # compose runs the motion-capture stack
    for name in stack:
        assert deps[name] == {"recorder": {"condition": "service_healthy"}}, name
    assert deps["sim"] == {n: {"condition": "service_healthy"} for n in ("recorder", *stack)}
    # Every service waits for (so outlives) nothing but the recorder's health.
    grace = {name: _grace_s(svc["stop_grace_period"]) for name, svc in services.items()}
    assert grace["recorder"] >= 10.0 and grace["recorder"] >= max(grace.values())
    for svc in services.values():
        assert svc.get("restart", "no") == "no"  # a run ends; nothing restarts it


def test_images_build_per_service_from_the_dockerfile():
    stages = re.findall(r"^FROM\s+\S+\s+AS\s+(\S+)", DOCKERFILE.read_text(), re.M | re.I)
    assert re.search(r"^ARG BASE_IMAGE=python:3.11-slim$", DOCKERFILE.read_text(), re.M)
    images = set()
    for name, svc in load_compose()["services"].items():
        build = svc["build"]
        assert (
            COMPOSE_FILE.parent / build["context"] / build["dockerfile"]
        ).resolve() == DOCKERFILE
        assert build["target"] == name and name in stages
        assert interpolate(build["args"]["BASE_IMAGE"], {}) == "python:3.11-slim"
        assert interpolate(build["args"]["BASE_IMAGE"], {"SBIP_BASE_IMAGE": "b:1"}) == "b:1"
        images.add(interpolate(svc["image"], {}))
    assert len(images) == len(load_compose()["services"])


def _deps_module():
    spec = importlib.util.spec_from_file_location("sbip_docker_deps", ROOT / "docker" / "deps.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _names(reqs: list[str]) -> set[str]:
    return {re.match(r"[A-Za-z0-9_.-]+", r)[0].lower().replace("_", "-") for r in reqs}


def test_each_image_installs_only_its_services_dependencies():
    deps = _deps_module()
    want = {
        "sim": {"mujoco", "pin"},
        "planner": {"piqp", "pin"},
        "wbc": {"piqp", "pin"},
        "estimator": {"pin"},
        "recorder": set(),
    }
    runtime = _names(deps.requirements(ROOT, "runtime"))
    assert {"eclipse-zenoh", "mcap", "msgpack", "numpy"} <= runtime
    for service, heavy in want.items():
        names = _names(deps.requirements(ROOT, service))
        assert runtime <= names, service
        assert names & {"mujoco", "pin", "piqp"} == heavy, service
        assert "sbip" not in names
    # The Dockerfile gives planner and wbc one dependency layer (the planner's list).
    assert deps.requirements(ROOT, "planner") == deps.requirements(ROOT, "wbc")
    assert deps.requirements(ROOT, "model") == deps.requirements(ROOT, "estimator")
    house = _names(deps.requirements(ROOT, "wheelhouse"))
    assert set().union(*(_names(deps.requirements(ROOT, s)) for s in want)) == house
    assert _names(deps.requirements(ROOT, "build")) == {"hatchling"}


# ---- with a Docker engine ----------------------------------------------------------------


def _compose_cmd() -> list[str]:
    if shutil.which("docker"):
        v2 = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
        if v2.returncode == 0:
            return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    pytest.skip("SBIP_DOCKER=1 but neither `docker compose` nor docker-compose is installed")


def _run(cmd: list[str], env: dict[str, str], timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run(
        cmd,
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
    )


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SBIP_") or k in (
        "SBIP_BASE_IMAGE", "SBIP_PIP_NO_INDEX")}  # fmt: skip
    env.setdefault("SBIP_BASE_IMAGE", "python:3.11-slim")
    return {**env, "SBIP_TAG": "test", **extra}


@pytest.fixture(scope="module")
def images() -> list[str]:
    """Build the five images (SBIP_TAG=test) with Compose; return the compose command."""
    if not DOCKER:
        pytest.skip(NO_DOCKER)
    compose = _compose_cmd()
    out = _run([*compose, "build"], _env(), timeout=1800)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    return compose


@pytest.mark.skipif(not DOCKER, reason=NO_DOCKER)
def test_compose_file_is_valid_for_the_installed_compose():
    out = _run([*_compose_cmd(), "config", "-q"], _env(), timeout=60)
    assert out.returncode == 0, out.stderr


@pytest.mark.timeout(2400)
@pytest.mark.skipif(not DOCKER, reason=NO_DOCKER)
def test_images_hold_only_their_services_dependencies(images):
    probe = (
        "import importlib.util as u, json; print(json.dumps(sorted(m for m in "
        "('mujoco', 'pinocchio', 'piqp', 'sbip', 'sbip_sim', 'sbip_estimator', "
        "'sbip_planner', 'sbip_wbc') if u.find_spec(m))))"
    )
    want = {
        "sim": ["mujoco", "pinocchio", "sbip", "sbip_sim"],
        "estimator": ["pinocchio", "sbip", "sbip_estimator"],
        "planner": ["pinocchio", "piqp", "sbip", "sbip_planner"],
        "wbc": ["pinocchio", "piqp", "sbip", "sbip_wbc"],
        "recorder": ["sbip"],
    }
    for service, modules in want.items():
        out = _run(
            ["docker", "run", "--rm", "--network", "host", "--entrypoint", "python",
             f"sbip-{service}:test", "-c", probe],
            _env(),
            timeout=120,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout) == modules, service


@pytest.mark.timeout(2400)
@pytest.mark.skipif(not DOCKER, reason=NO_DOCKER)
def test_compose_up_walks_and_down_leaves_a_closed_recording(images, tmp_path, base_port):
    compose = [*images, "-p", f"sbiptest{os.getpid()}"]
    runs = tmp_path / "runs"
    runs.mkdir()
    scenario = ["--duration", "2.5", "--base-port", str(base_port)]
    env = _env(
        SBIP_RUNS=str(runs),
        SBIP_RECORD="compose.mcap",
        SBIP_ARGS=" ".join(scenario),
        SBIP_NAMESPACE=f"sbip/compose{os.getpid()}",
    )
    logs = ""
    try:
        up = _run([*compose, "up", "-d", "--no-build"], env, timeout=300)
        assert up.returncode == 0, up.stdout + up.stderr
        sim = _run([*compose, "ps", "-q", "sim"], env, timeout=60).stdout.strip()
        assert sim, "no sim container"
        # The sim ends the run at --duration and exits; the others keep running.
        waited = _run(["docker", "wait", sim], env, timeout=300)
        logs = _run([*compose, "logs", "--no-color"], env, timeout=60).stdout
        assert waited.stdout.strip() == "0", logs[-6000:]
    finally:
        down = _run([*compose, "down"], env, timeout=300)
    assert down.returncode == 0, down.stdout + down.stderr

    path = runs / "compose.mcap"
    with path.open("rb") as f:  # summary and indexes written: the recorder closed it
        summary = make_reader(f, validate_crcs=True).get_summary()
    assert summary is not None
    assert STACK_KEYS <= {c.topic for c in summary.channels.values()}
    assert {c.metadata["namespace"] for c in summary.channels.values()} == {env["SBIP_NAMESPACE"]}
    meta = read_metadata(path)["recording"]
    assert json.loads(meta["gaps"]) == [], logs[-6000:]
    # The recorder stopped last: it heard every other service's final status.
    assert json.loads(meta["final_status_missing"]) == [], logs[-6000:]
    counts = Counter(m.key for m in read_messages(path))
    assert counts["robot/state"] == counts["robot/command"] == counts["sim/truth"] == 501
    assert counts["estimator/terrain"] == 501 and counts["planner/plan"] == 251
    # The containers resolved the configuration the native launcher resolves.
    native_cfg = config_from_args(_up_parser().parse_args(scenario))
    assert recorded_config(path) == json.loads(json.dumps(native_cfg))

    from sbip.kpi_mcap import kpis_from_mcap

    kpi = kpis_from_mcap(path)
    assert kpi["fell"] == 0.0, kpi
    # 1.5 s of walking at 0.15 m/s. The same scenario run natively (lockstep: the same
    # numbers) scores h_RMSE 0.068, l_RMSE 0.037 m/s, progress 0.178 m; a robot standing
    # under the command scores h_RMSE 0.15 and progress 0, and fails.
    assert kpi["h_rmse"] <= 2 * 0.068 and kpi["l_rmse"] <= 2 * 0.037, kpi
    assert kpi["progress"] >= 0.8 * 0.178, kpi
