"""The stack in containers: docker-compose.yml against the native launcher, and for real.

The drift tests need no Docker: they read docker-compose.yml (and docker/Dockerfile) and
check that every service runs the command ``sbip up`` would start for it
(``sbip.runtime.launcher.stack_commands``), with the same flags and config files, in client mode
through the router container on an internal network (no host networking, no published
port), each with only its own credentials; that the health checks look at the same stack;
and that Compose starts the router, then the recorder, first and stops them last.

The system test builds the images, runs a short scenario with ``up -d``, checks that
every container is on the stack's own network and that only the router listens, waits
for the sim to end the run, stops everything with ``down``, reads and scores the
recording, and compares its payloads with a native ``sbip up`` run of the same scenario
(lockstep: byte for byte). It needs a Docker engine: ``SBIP_DOCKER=1``, which
``.ci/docker.sh`` sets once one runs (it also sets ``SBIP_BASE_IMAGE`` and
``SBIP_PIP_NO_INDEX`` for machines without a registry).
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
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from sbip.cli.args import add_common_args, config_from_args
from sbip.cli.main import _up_parser
from sbip.config.layers import resolve
from sbip.paths import data_dir
from sbip.recording.mcap_io import read_messages, read_metadata, recorded_config
from sbip.runtime.launcher import controllers, forwarded_flags, stack_commands

yaml = pytest.importorskip("yaml", reason="PyYAML is in the dev extra: pip install -e '.[dev]'")

ROOT = Path(__file__).resolve().parents[1]
ROUTER = "router"  # the compose service that runs `sbip router`, not a stack service
ROUTER_ENDPOINT = "tcp/router:7447"  # where every service connects: its service name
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
    # (The live-view flags start a bridge of their own, which compose does not run.)
    skip = {"record", "log_dir", "no_kpi", "foxglove", "wait_viewer"}
    flags = forwarded_flags(parser, args, skip=skip)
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
    services = stack_services_of(load_compose())
    expected = native(argv, f"/runs/{record}")
    assert list(services) == list(expected)
    for name, svc in services.items():
        command = shlex.split(interpolate(svc["command"], env))
        assert command[:2] == expected[name][:2], name
        assert parsed(command) == parsed(expected[name]), name


def stack_services_of(compose: dict) -> dict:
    """The compose services that are stack services (all but the router)."""
    return {n: s for n, s in compose["services"].items() if n != ROUTER}


def router_script(router: dict, env: dict[str, str]) -> tuple[list[str], list[str], list[str]]:
    """The router container's two commands: (sbip certs argv, sbip router argv, the
    stack flags both get)."""
    sh, dash_c, script, arg0 = router["entrypoint"]
    assert (sh, dash_c, arg0) == ("sh", "-c", "sbip")
    certs, serve = (part.strip() for part in script.split("&&"))
    flags = shlex.split(interpolate(router["command"], env))
    return shlex.split(certs.replace('"$$@"', "")), shlex.split(serve), flags


@pytest.mark.parametrize(("env", "argv", "record"), SCENARIOS)
def test_router_makes_the_stacks_credentials_then_serves_on_the_network(env, argv, record):
    compose = load_compose()
    router = compose["services"][ROUTER]
    certs, serve, flags = router_script(router, env)
    # The credentials of the stack the services run: the same scenario and bus flags.
    assert certs == ["sbip", "certs", "/stack-credentials", "--split", "--quiet"]
    recorder = parsed(shlex.split(interpolate(compose["services"]["recorder"]["command"], env)))
    mine = parsed(["service", "recorder", *flags])
    for key in ("record", "expect"):
        recorder.pop(key)
        mine.pop(key)
    assert mine == recorder
    # It serves on every address of its container, on the port the services connect to;
    # exec: the router is the container's process and gets its SIGTERM.
    assert serve[:3] == ["exec", "sbip", "router"]
    listen = serve[serve.index("--listen") + 1]
    assert listen == "tcp/0.0.0.0:" + ROUTER_ENDPOINT.rsplit(":", 1)[1]
    assert interpolate(router["environment"]["SBIP_CREDENTIALS"], {}) == "/stack-credentials/router"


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
    compose = load_compose()
    # The router's: a client handshake as the read-only identity, with the stack's flags.
    check = shlex.split(interpolate(compose["services"][ROUTER]["healthcheck"]["test"], env))
    observer = "SBIP_CREDENTIALS=/stack-credentials/observer"
    assert check[:4] == [observer, "exec", "sbip-healthcheck", ROUTER]
    assert check[4:] == router_script(compose["services"][ROUTER], env)[2]
    for name, svc in stack_services_of(compose).items():
        check = shlex.split(interpolate(svc["healthcheck"]["test"], env))
        # exec: the engine's timeout then kills the check itself, not only a shell.
        assert check[:3] == ["exec", "sbip-healthcheck", name]
        flags = vars(service_parser().parse_args(["service", name, *check[3:]]))
        command = parsed(shlex.split(interpolate(svc["command"], env)))
        # The same scenario and bus flags; the slot names the service (sim: the backend).
        for key in ("name", "record", "expect", "wait_for"):
            command.pop(key)
            flags.pop(key)
        assert flags == command, name


def test_services_meet_through_the_router_on_an_internal_network():
    compose = load_compose()
    # One network of the stack's own, internal: no gateway, no route out.
    assert compose["networks"] == {"bus": {"internal": True}}
    for name, svc in compose["services"].items():
        # No host networking and nothing published on the host.
        assert "network_mode" not in svc and "ports" not in svc and "expose" not in svc, name
        assert svc["networks"] == ["bus"], name
        env = svc["environment"]
        # Client mode to the router by its service name; nobody listens but the router.
        assert env["SBIP_BUS_MODE"] == "client", name
        assert env["SBIP_CONNECT"] == ROUTER_ENDPOINT, name
        assert "SBIP_LISTEN" not in env, name
        assert "SBIP_SECURITY" not in env, name  # never open: off loopback is TLS only
        assert interpolate(str(env.get("SBIP_NAMESPACE", "")), {}) == "", name
        assert interpolate(str(env.get("SBIP_NAMESPACE", "")), {"SBIP_NAMESPACE": "a/b"}) == "a/b"
        # The config files are those the native launcher reads, mounted read-only.
        mounts = {}
        for volume in svc["volumes"]:
            src, dst, *mode = interpolate(volume, {}).split(":")
            mounts[dst] = ((COMPOSE_FILE.parent / src).resolve(), mode)
        assert env["SBIP_DATA_DIR"] == "/sbip", name
        assert mounts["/sbip/config"] == (data_dir("config").resolve(), ["ro"]), name
        # Credentials: the router writes them all; every other container mounts only its
        # own folder, read-only. The images hold none.
        creds = (COMPOSE_FILE.parent / "runs" / "credentials").resolve()
        if name == ROUTER:
            assert mounts["/stack-credentials"] == (creds, []), name
        else:
            assert env["SBIP_CREDENTIALS"] == "/credentials", name
            assert mounts["/credentials"] == (creds / name, ["ro"]), name
    recorder = compose["services"]["recorder"]
    record_dir = next(v for v in recorder["volumes"] if v.endswith(":/runs"))
    assert interpolate(record_dir, {}) == "./runs:/runs"
    assert interpolate(record_dir, {"SBIP_RUNS": "/data"}) == "/data:/runs"
    # The recordings' folder holds the credentials folder: hidden from the recorder.
    assert recorder["tmpfs"] == "/runs/credentials"


def test_router_serves_its_credentials_namespace_and_its_health_check_sees_it(tmp_path):
    """The router container's two programs for real, on loopback: ``sbip router`` given
    only its credentials serves their namespace (the compose router gets no
    --namespace), and ``sbip-healthcheck router`` passes through mutual TLS as the
    observer, and fails (one line, exit 1) where no router answers."""
    from sbip.testing import free_port_block, stop_process

    ns = "sbip/compose-router-test"
    creds = tmp_path / "credentials"
    made = subprocess.run(
        [sys.executable, "-m", "sbip", "certs", str(creds), "--split", "--quiet",
         "--namespace", ns], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    port = free_port_block()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SBIP_")}
    router = subprocess.Popen(
        [sys.executable, "-m", "sbip", "router", "--listen", f"tcp/127.0.0.1:{port}"],
        env={**env, "SBIP_CREDENTIALS": str(creds / "router")},
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        line = router.stdout.readline()
        assert f"listening on tcp/127.0.0.1:{port} (mutual TLS" in line, line

        def check(slot: str, at: int, *flags: str) -> subprocess.CompletedProcess:
            return subprocess.run(
                [sys.executable, str(ROOT / "docker" / "healthcheck.py"), slot,
                 "--namespace", ns, "--timeout", "2", *flags],
                env={**env, "SBIP_CREDENTIALS": str(creds / "observer"),
                     "SBIP_BUS_MODE": "client", "SBIP_CONNECT": f"tcp/127.0.0.1:{at}"},
                capture_output=True, text=True, timeout=60,
            )  # fmt: skip

        ok = check(ROUTER, port)
        assert ok.returncode == 0, ok.stderr
        # No router there: exit 1 with one line, no traceback.
        down = check(ROUTER, port + 1)
        assert down.returncode == 1 and len(down.stderr.strip().splitlines()) == 1, down.stderr
        # Through the router, a service that is not up is not healthy.
        absent = check("wbc", port)
        assert absent.returncode == 1 and "wbc not alive" in absent.stderr, absent.stderr
    finally:
        stop_process(router)


def _grace_s(text: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m)", text)
    assert m, text
    return float(m[1]) * {"ms": 1e-3, "s": 1.0, "m": 60.0}[m[2]]


def test_start_and_stop_order():
    """Compose starts a service after its dependencies and stops it before them: the
    router must start first (it makes the credentials) and stop last (everyone talks
    through it), the recorder start right after it and stop before it (it records the
    others' final status), the sim (the clock) start last, once every other is healthy."""
    services = load_compose()["services"]
    deps = {name: svc.get("depends_on", {}) for name, svc in services.items()}
    healthy = {"condition": "service_healthy"}
    assert deps[ROUTER] == {}
    assert deps["recorder"] == {ROUTER: healthy}
    stack = controllers(resolve("anymal_c"))  # compose runs the motion-capture stack
    for name in stack:
        assert deps[name] == {ROUTER: healthy, "recorder": healthy}, name
    assert deps["sim"] == {n: healthy for n in (ROUTER, "recorder", *stack)}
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
        # Every image is built here from the base image: none is pulled.
        assert interpolate(build["args"]["BASE_IMAGE"], {}) == "python:3.11-slim"
        assert interpolate(build["args"]["BASE_IMAGE"], {"SBIP_BASE_IMAGE": "b:1"}) == "b:1"
        images.add(interpolate(svc["image"], {}))
    assert len(images) == len(load_compose()["services"])
    # The router image is the recorder's (the runtime alone) with sbip router's command.
    assert re.search(r"^FROM recorder AS router$", DOCKERFILE.read_text(), re.M)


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
    # SBIP_COMPOSE_TAG: another tag than "test" for the built images (parallel checkouts).
    tag = os.environ.get("SBIP_COMPOSE_TAG", "test")
    return {**env, "SBIP_TAG": tag, **extra}


@pytest.fixture(scope="module")
def images() -> list[str]:
    """Build the six images (SBIP_TAG=test) with Compose; return the compose command."""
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
        "router": ["sbip"],
    }
    for service, modules in want.items():
        out = _run(
            ["docker", "run", "--rm", "--network", "none", "--entrypoint", "python",
             f"sbip-{service}:{_env()['SBIP_TAG']}", "-c", probe],
            _env(),
            timeout=120,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout) == modules, service


def _docker_json(*cmd: str) -> list[dict]:
    out = _run(["docker", *cmd], _env(), timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


DOCKER_DNS = "127.0.0.11"  # the engine's resolver in each container of a user network


def _listening(container: str) -> set[tuple[str, int]]:
    """(address, port) of every TCP socket listening in the container's network
    namespace (its /proc/net/tcp), less the engine's own resolver."""
    import ipaddress

    out = _run(["docker", "exec", container, "cat", "/proc/net/tcp", "/proc/net/tcp6"],
               _env(), timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    found = set()
    for line in out.stdout.splitlines()[1:]:
        fields = line.split()
        if len(fields) < 4 or fields[3] != "0A":  # 0A: LISTEN
            continue
        addr, port = fields[1].split(":")
        raw = bytes.fromhex(addr)
        # /proc/net/tcp* print addresses as 32-bit words in host (little-endian) order.
        raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
        ip = str(ipaddress.ip_address(raw))
        if ip != DOCKER_DNS:
            found.add((ip, int(port, 16)))
    return found


def _payloads(path: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for m in read_messages(path):
        if not m.key.endswith("/status"):
            out.setdefault(m.key, []).append(m.payload)
    return out


@pytest.mark.timeout(2400)
@pytest.mark.skipif(not DOCKER, reason=NO_DOCKER)
def test_compose_up_walks_and_down_leaves_a_closed_recording(images, tmp_path, base_port):
    project = f"sbiptest{os.getpid()}"
    compose = [*images, "-p", project]
    runs = tmp_path / "runs"
    runs.mkdir()
    # No --base-port: the stack's ports are on its own network, not the host's.
    scenario = ["--duration", "2.5"]
    env = _env(
        SBIP_RUNS=str(runs),
        SBIP_RECORD="compose.mcap",
        SBIP_ARGS=" ".join(scenario),
        SBIP_NAMESPACE=f"sbip/compose{os.getpid()}",
    )
    logs = ""
    networks: dict[str, dict] = {}
    try:
        t0 = time.monotonic()
        up = _run([*compose, "up", "-d", "--no-build"], env, timeout=300)
        assert up.returncode == 0, up.stdout + up.stderr
        t_up = time.monotonic() - t0
        ids = {
            name: _run([*compose, "ps", "-q", name], env, timeout=60).stdout.strip()
            for name in load_compose()["services"]
        }
        assert all(ids.values()), ids
        # Every container on the stack's internal network, none on the host's, nothing
        # published; only the router listens (in its own network namespace).
        for name, info in zip(ids, _docker_json("inspect", *ids.values()), strict=True):
            networks[name] = info
        for name in ("router", "recorder", "estimator", "planner", "wbc"):
            networks[name]["listening"] = _listening(ids[name])
        net = _docker_json("network", "inspect", f"{project}_bus")[0]
        if os.geteuid() == 0:  # another process's namespace link needs root
            host_ns = os.stat("/proc/self/ns/net").st_ino
            pid = networks[ROUTER]["State"]["Pid"]
            assert os.stat(f"/proc/{pid}/ns/net").st_ino != host_ns
        sim = ids["sim"]
        # The sim ends the run at --duration and exits; the others keep running.
        waited = _run(["docker", "wait", sim], env, timeout=300)
        t_run = time.monotonic() - t0
        logs = _run([*compose, "logs", "--no-color"], env, timeout=60).stdout
        assert waited.stdout.strip() == "0", logs[-6000:]
    finally:
        down = _run([*compose, "down"], env, timeout=300)
    assert down.returncode == 0, down.stdout + down.stderr

    assert net["Internal"] is True and net["Driver"] == "bridge"
    for name, info in networks.items():
        assert info["HostConfig"]["NetworkMode"] == f"{project}_bus", name
        assert list(info["NetworkSettings"]["Networks"]) == [f"{project}_bus"], name
        assert not info["HostConfig"]["PortBindings"], name
        assert not any(info["NetworkSettings"]["Ports"].values()), name
    assert networks[ROUTER]["listening"] == {("0.0.0.0", 7447)}
    for name in ("recorder", "estimator", "planner", "wbc"):
        assert networks[name]["listening"] == set(), name  # client mode: listens nowhere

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

    from sbip.analysis.kpi_mcap import kpis_from_mcap

    kpi = kpis_from_mcap(path)
    assert kpi["fell"] == 0.0, kpi
    # 1.5 s of walking at 0.15 m/s. The same scenario run natively (lockstep: the same
    # numbers) scores h_RMSE 0.068, l_RMSE 0.037 m/s, progress 0.178 m; a robot standing
    # under the command scores h_RMSE 0.15 and progress 0, and fails.
    assert kpi["h_rmse"] <= 2 * 0.068 and kpi["l_rmse"] <= 2 * 0.037, kpi
    assert kpi["progress"] >= 0.8 * 0.178, kpi

    # The same scenario natively (the host's venv, a loopback peer mesh): lockstep, so
    # every payload but the status reports is the same, byte for byte.
    host = tmp_path / "host.mcap"
    t0 = time.monotonic()
    native_run = subprocess.run(
        [sys.executable, "-m", "sbip", "up", *scenario, "--base-port", str(base_port),
         "--record", str(host), "--log-dir", str(tmp_path / "host.logs"), "--no-kpi"],
        env={k: v for k, v in os.environ.items() if not k.startswith("SBIP_")},
        capture_output=True, text=True, timeout=600, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    t_host = time.monotonic() - t0
    assert native_run.returncode == 0, native_run.stdout[-3000:] + native_run.stderr[-3000:]
    a, b = _payloads(host), _payloads(path)
    assert a.keys() == b.keys() and len(a["robot/state"]) == 501
    for key in a:
        assert len(a[key]) == len(b[key]), key
        assert a[key] == b[key], f"{key} differs between the containers and the host"
    print(
        f"\ncompose: up -d {t_up:.1f} s (router, then recorder, then controllers healthy), "
        f"up to the sim's exit {t_run:.1f} s; the same run on the host {t_host:.1f} s "
        f"(load {os.getloadavg()[0]:.1f})"
    )
