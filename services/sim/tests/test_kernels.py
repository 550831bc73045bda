"""The compiled physics step equals the numpy reference bit for bit.

Equality is exact (``array_equal``, stronger than the 1e-12 the brief asks): the
compiled step calls the BLAS, LAPACK and MuJoCo routines numpy and the bindings call, so
lockstep runs stay byte-identical. The goldens (recorded by the reference emulator) are
replayed through the compiled emulator and must give back every recorded state and truth,
bit for bit on a CPU that rounds as the recording's did (skipped, saying so, on another).
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
from sbip_sim.command_box import command_fields
from sbip_sim.emulator import Emulator
from sbip_sim.fastpath import FastContact, ncon_view
from sbip_sim.kernels.native import load_error
from sbip_sim.kernels.terrain_force import terrain_step
from sbip_sim.terrain import Terrain, TerrainParams

from sbip.config.layers import resolve
from sbip.recording.mcap_io import read_messages
from sbip.regress.config import recording_config

pytestmark = pytest.mark.skipif(load_error() is not None, reason=str(load_error()))

GOLDEN = Path(__file__).resolve().parents[3] / "tests" / "golden"
STATE = ("q", "v", "imu_angular_velocity", "imu_linear_acceleration", "imu_orientation")
MJ_FIELDS = ("qpos", "qvel", "qacc", "qfrc_applied", "act")
TERRAIN_FIELDS = ("anchor", "anchored", "forces", "slipping")


def _pair(robot: str, terrain: str, overrides: dict | None = None, **sim: object):
    """A reference and a compiled emulator of the same configuration."""
    out = []
    for kernel in ("reference", "compiled"):
        extra = {**(overrides or {}), "sim": {"physics_kernel": kernel, **sim}}
        out.append(Emulator(resolve(robot, terrain, overrides=extra)))
    assert out[0].kernel == "reference" and out[1].kernel == "compiled"
    return out[0], out[1]


def _assert_same(ref: Emulator, fast: Emulator, where: str) -> None:
    for name in MJ_FIELDS:
        a, b = getattr(ref.data, name), getattr(fast.data, name)
        assert np.array_equal(a, b), f"{where}: data.{name} differs by {np.abs(a - b).max()}"
    for name in TERRAIN_FIELDS:
        a, b = getattr(ref.terrain, name), getattr(fast.terrain, name)
        assert np.array_equal(a, b), f"{where}: terrain.{name}"
    assert np.array_equal(ref.tau_applied, fast.tau_applied), where
    assert (ref.step_count, ref.tau_clamped, ref.base_contact, ref.leg_contact) == (
        fast.step_count,
        fast.tau_clamped,
        fast.base_contact,
        fast.leg_contact,
    ), where
    ta, tb = ref.truth(), fast.truth()
    for key, value in ta.items():
        assert np.array_equal(np.asarray(value), np.asarray(tb[key])), f"{where}: truth {key}"


def _scripted_commands(em: Emulator, rng: np.random.Generator, ticks: int) -> list[dict]:
    """Stand, then squat, kick feet sideways (slip), lift legs (release) and push hard."""
    hold = em.hold_command()
    n = em.n_joints
    out = []
    for k in range(ticks):
        cmd = {key: value.copy() for key, value in hold.items()}
        phase = (k // 25) % 4
        if phase == 1:  # joint targets swing: feet slide and stick again
            cmd["q_des"] += 0.35 * np.sin(0.3 * k + np.arange(n))
        elif phase == 2:  # feed-forward torques: saturation, lift-off, pulling
            cmd["tau"] = rng.normal(0.0, 0.6 * em.torque_limit, n)
        elif phase == 3:  # random targets and gains
            cmd["q_des"] += rng.normal(0.0, 0.3, n)
            cmd["kd"] = rng.uniform(0.0, 2.0, n) * cmd["kd"]
        out.append(cmd)
    return out


@pytest.mark.parametrize("robot", ["anymal_c", "solo12"])
@pytest.mark.parametrize("terrain", ["rigid", "soft", "incline"])
def test_compiled_emulator_equals_reference_on_scripted_sequences(robot, terrain):
    name = {"rigid": "rigid", "soft": "soft_anymal" if robot == "anymal_c" else "soft_solo"}
    incline = {"terrain": {"incline_deg": 10.0, "kp": 3000.0, "kd": 80.0, "mu": 0.4}}
    overrides = incline if terrain == "incline" else None
    ref, fast = _pair(robot, name.get(terrain, "rigid"), overrides)
    rng = np.random.default_rng(7)
    slipped = released = 0
    for k, cmd in enumerate(_scripted_commands(ref, rng, 160)):
        ref.step_control(cmd)
        fast.step_control(cmd)
        _assert_same(ref, fast, f"{robot} {terrain} tick {k}")
        slipped += int(ref.terrain.slipping.any())
        released += int((~ref.terrain.anchored).any())
    # The sequence must reach the active-set branches it is meant to test.
    assert slipped > 0 and released > 0


def test_compiled_emulator_equals_reference_with_safe_mode_and_bad_commands():
    ref, fast = _pair("anymal_c", "soft_anymal")
    bad = [None, {"tau": np.full(12, np.nan)}, {"tau": np.zeros(3)}]
    for k in range(30):
        cmd = bad[k % 3] if k % 4 == 0 else ref.hold_command()
        ref.step_control(cmd)
        fast.step_control(cmd)
        _assert_same(ref, fast, f"tick {k}")


def test_explicit_scheme_compiled_equals_reference():
    ref, fast = _pair("solo12", "soft_solo", terrain_scheme="explicit")
    rng = np.random.default_rng(3)
    for k, cmd in enumerate(_scripted_commands(ref, rng, 60)):
        ref.step_control(cmd)
        fast.step_control(cmd)
        _assert_same(ref, fast, f"explicit tick {k}")


@pytest.mark.parametrize("n_feet", [1, 2, 4])
@pytest.mark.parametrize("scheme", ["implicit", "explicit"])
def test_terrain_kernel_equals_terrain_on_random_contacts(n_feet, scheme):
    """Random feet, velocities and Delassus matrices: stick, slip, release, pulling."""
    rng = np.random.default_rng(n_feet)
    params = TerrainParams(kp=2000.0, kd=100.0, mu=0.6, incline_deg=7.0, scheme=scheme)
    ref = Terrain(params, n_feet, 0.02)
    model, data = _free_block(n_feet)
    fast_terrain = Terrain(params, n_feet, 0.02)
    from sbip_sim.contact import TerrainContact

    fast = FastContact(model, data, TerrainContact(model, np.arange(n_feet), fast_terrain),
                       np.zeros(0, int), np.zeros(0, int), 1.0, 1.0)  # fmt: skip
    dt = float(model.opt.timestep)
    branches = set()
    for trial in range(1500):
        centers = rng.normal(0.0, 0.01, (n_feet, 3)) + [0.0, 0.0, 0.015]
        velocities = rng.normal(0.0, 0.3, (n_feet, 3))
        free = velocities + rng.normal(0.0, 0.2, (n_feet, 3))
        root = rng.normal(0.0, 1.0, (3 * n_feet, 3 * n_feet))
        delassus = root @ root.T * 10.0 ** rng.uniform(-1, 2) + np.eye(3 * n_feet)
        if trial % 7 == 0:
            ref.reset()
            fast_terrain.reset()
        a = ref.step(centers, velocities, dt, free, delassus).copy()
        ok = terrain_step(
            centers.ravel(), velocities.ravel(), free.ravel(), delassus.ravel(),
            scheme == "implicit", fast.tp, fast.st, fast.ws,
        )  # fmt: skip
        assert ok
        assert np.array_equal(a, fast_terrain.forces), trial
        for name in TERRAIN_FIELDS:
            assert np.array_equal(getattr(ref, name), getattr(fast_terrain, name)), (trial, name)
        active = ref.signed_distance(centers) < 0.0
        branches.add(("slip", bool(ref.slipping.any())))
        branches.add(("released", bool((active & ~ref.anchored).any())))
    assert {("slip", True), ("released", True)} <= branches


def _free_block(n_feet: int) -> tuple[mujoco.MjModel, mujoco.MjData]:
    spec = mujoco.MjSpec()
    spec.option.timestep = 5e-4
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    body = spec.worldbody.add_body()
    body.add_freejoint()
    for k in range(n_feet):
        geom = body.add_geom()
        geom.type = mujoco.mjtGeom.mjGEOM_SPHERE
        geom.size = np.array([0.02, 0.0, 0.0])
        geom.pos = np.array([0.1 * k, 0.0, 0.0])
        geom.contype = geom.conaffinity = 0
        site = body.add_site()
        site.pos = np.array([0.1 * k, 0.0, 0.0])
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


@pytest.mark.parametrize("scheme", ["implicit", "explicit"])
def test_compiled_contact_apply_equals_reference_on_blocks(make_block, scheme):
    """A sliding block on an incline: TerrainContact.apply and its compiled twin."""
    ref = make_block(kp=5000.0, kd=50.0, mu=0.3, incline_deg=20.0, radius=0.02,
                     offsets=np.array([[0.1, 0.1, 0], [-0.1, 0.1, 0], [0, -0.1, 0]]),
                     scheme=scheme)  # fmt: skip
    twin = make_block(kp=5000.0, kd=50.0, mu=0.3, incline_deg=20.0, radius=0.02,
                      offsets=np.array([[0.1, 0.1, 0], [-0.1, 0.1, 0], [0, -0.1, 0]]),
                      scheme=scheme)  # fmt: skip
    fast = FastContact(twin.model, twin.data, twin.contact, np.zeros(0, int),
                       np.zeros(0, int), 1.0, 1.0)  # fmt: skip
    for block in (ref, twin):
        block.place([0.0, 0.0, 0.015], velocity=[0.5, 0.2, -0.3])
    rng = np.random.default_rng(11)
    for k in range(3000):
        push = np.zeros(6)
        if k % 500 > 400:  # lift and drop: release and fresh anchors
            push[2] = 300.0
        push[:2] = rng.normal(0.0, 20.0, 2)
        ref.push[:] = push
        a = ref.step()
        b = fast.apply(push).copy()
        mujoco.mj_step2(twin.model, twin.data)
        mujoco.mj_step1(twin.model, twin.data)
        assert np.array_equal(a, b), k
        assert np.array_equal(ref.data.qpos, twin.data.qpos), k
        assert np.array_equal(ref.data.qfrc_applied, twin.data.qfrc_applied), k


@pytest.mark.parametrize("name", ["anymal_soft", "anymal_rigid", "solo12_soft", "solo12_rigid"])
def test_compiled_emulator_reproduces_golden_lockstep_run(name):
    """Replay the recorded commands: every recorded state and truth, bit for bit, on a CPU
    that rounds as the recording's did. Another CPU rounds the first step differently
    (numba compiles for the host's SIMD width and fused multiply-adds, MuJoCo picks its
    SIMD path at run time; Intel-recorded goldens on an AMD EPYC: 1e-16 at the first step,
    3e-12 at 1 s, 1.6e-2 after a touchdown at 1.98 s): skipped there, saying so."""
    path = GOLDEN / f"{name}.mcap"
    cfg = recording_config(path, {})
    em = Emulator(cfg)
    assert em.kernel == "compiled"
    states, truths, commands = {}, {}, {}
    for rec in read_messages(path, {"robot/state", "sim/truth", "robot/command"}):
        msg = rec.decode()
        if rec.key == "robot/state":
            states[msg["header"]["stamp"]] = msg
        elif rec.key == "sim/truth":
            truths[msg["header"]["stamp"]] = msg
        else:
            commands[msg["header"]["input_stamp"]] = msg
    assert len(states) > 300
    order = sorted(states)
    for stamp in order:
        assert em.time_ns == stamp
        state, truth = em.state(), em.truth()
        same = [np.array_equal(state[key], states[stamp][key]) for key in STATE]
        if stamp == order[1] and not all(same):
            worst = max(np.abs(state[k] - states[stamp][k]).max() for k in STATE)
            pytest.skip(
                f"this CPU rounds differently from the golden's ({worst:.1e} at the first step)"
            )
        for key, ok in zip(STATE, same, strict=True):
            assert ok, (name, stamp, key)
        for key, value in truths[stamp].items():
            if key != "header":
                assert np.array_equal(np.asarray(truth[key]), np.asarray(value)), (stamp, key)
        if stamp == max(states) or em.base_contact and cfg["sim"].get("stop_on_fall"):
            break
        em.step_control(command_fields(commands.get(stamp)))


@pytest.mark.parametrize("robot", ["anymal_c", "solo12"])
def test_body_contact_points_equal_numpy(robot):
    """The collision points' plane distances, bit for bit, at random configurations."""
    em = Emulator(resolve(robot, "rigid", overrides={"terrain": {"incline_deg": 5.0}}))
    rng = np.random.default_rng(5)
    d = em.data
    for _ in range(200):
        d.qpos[:3] = rng.normal(0.0, 0.3, 3)
        quat = rng.normal(size=4)
        d.qpos[3:7] = quat / np.linalg.norm(quat)
        d.qpos[7:] = rng.normal(0.0, 1.0, em.model.nq - 7)
        mujoco.mj_kinematics(em.model, d)
        rotation = d.geom_xmat[em._coll_geoms].reshape(-1, 3, 3)
        points = em._coll_points
        world = d.geom_xpos[em._coll_geoms] + np.einsum("kij,kj->ki", rotation, points)
        dist = world @ em.normal - em._coll_radii
        base, leg = em._body_contacts()
        assert np.array_equal(em._coll_world, world.ravel())
        assert np.array_equal(em._coll_dist - em._coll_radii, dist)
        touching = dist <= 0.0
        assert (base, leg) == (touching[em._coll_is_base].any(), touching[~em._coll_is_base].any())


def test_command_validation_fast_check_agrees_with_reference():
    from sbip_sim.command_check import validate_command

    n = 12
    good = {"tau": np.zeros(n), "q_des": np.ones(n), "kp": np.ones(n), "kd": np.ones(n)}
    assert validate_command(good, n) is None
    cases = [
        ({**good, "tau": np.full(n, np.inf)}, "command tau is not finite"),
        ({**good, "kd": -np.ones(n)}, "command kd has negative gains"),
        ({**good, "q_des": np.zeros(3)}, "command q_des has shape (3,), expected (12,)"),
        ({**good, "v_des": [0.0] * n}, None),
        ({**good, "kp": np.ones(n, dtype=np.float32)}, None),
        ({**good, "q_des": np.ones(2 * n)[::2]}, None),
        ({**good, "v_des": [np.nan] * n}, "command v_des is not finite"),
    ]
    for command, reason in cases:
        assert validate_command(command, n) == reason


def test_ncon_view_aliases_mjdata_ncon_on_a_fresh_struct_every_time():
    """The compiled path reads MuJoCo's contact count through a view found by a sentinel
    search inside mjData (between solver_niter and energy). It must alias ``data.ncon``
    on every new struct (many emulators per process), follow it through mj_forward, and
    find exactly one hit each time."""
    model = Emulator(resolve("anymal_c", "rigid")).model
    for _ in range(50):
        data = mujoco.MjData(model)
        view = ncon_view(data)
        data.qpos[2] = 0.05  # base box through the floor: contacts
        mujoco.mj_forward(model, data)
        assert data.ncon > 0 and int(view[0]) == data.ncon
        data.qpos[2] = 2.0  # in the air: none
        mujoco.mj_forward(model, data)
        assert int(view[0]) == data.ncon == 0


def test_importing_the_package_stamps_its_cache_with_its_modules_digest():
    """The package guards its own cache at import (``sbip.runtime.numba_cache``): the stamp
    beside the cached kernels is the digest of every module of the package as it is now."""
    import sbip_sim.kernels as package

    from sbip.runtime.numba_cache import sources_digest

    assert {p.name for p in package.kernel_sources()} >= {"implicit_solve.py", "table.py"}
    if package._CACHE_DIR is None:
        pytest.skip("numba's cache folder could not be located")
    stamp = package._CACHE_DIR / package.STAMP_NAME
    assert stamp.read_text() == sources_digest(package.kernel_sources())


def test_warm_up_loads_the_kernels_a_run_calls_after_start_up():
    """A forked service inherits what the fork server's warm-up loaded; a kernel it leaves
    out is loaded from the cache at its first call, inside a control period (the command
    check's, at the first command). Checked in a fresh interpreter."""
    import subprocess
    import sys

    code = (
        "from sbip_sim.kernels import warm_up; warm_up()\n"
        "from sbip_sim.kernels.period_checks import command_finite\n"
        "from sbip_sim.kernels.terrain_force import terrain_step\n"
        "print(len(command_finite.signatures), len(terrain_step.signatures))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    counts = [int(x) for x in out.stdout.split()]
    assert counts[0] >= 1 and counts[1] >= 1, out.stdout
