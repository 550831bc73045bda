"""The emulator's physics steps (``Emulator.physics_step``), a batch in one call.

Per step: the drives, the terrain through ``contact_apply``, then ``mj_step2`` and the
next ``mj_step1`` (so ``qfrc_applied`` of the next step sees its kinematics), and the
divergence check. Status and latched flags come back in ``flags`` (indices ``F_*``).
"""

from __future__ import annotations

from sbip_sim.kernels.contact import contact_apply
from sbip_sim.kernels.drive import drive_torques
from sbip_sim.kernels.native import mj_step1, mj_step2, njit

STATUS_OK, STATUS_DIVERGED, STATUS_SINGULAR = 0, 1, 2
# A state coordinate this large has diverged: MuJoCo's mjMAXVAL, past which it warns
# "Nan, Inf or huge value" and (autoreset off) goes on integrating garbage.
MAX_STATE = 1e10
# flags[] written by physics_steps
F_STEPS, F_STATUS, F_CLAMPED, F_NCON = 0, 1, 2, 3


@njit(cache=True, inline="always")
def _finite(qpos, qvel):
    """Every coordinate of the state below MAX_STATE in magnitude (NaN fails)."""
    finite = True
    for j in range(qpos.shape[0]):
        finite &= abs(qpos[j]) < MAX_STATE
    for j in range(qvel.shape[0]):
        finite &= abs(qvel[j]) < MAX_STATE
    return finite


@njit(cache=True)
def physics_steps(mp, dp, steps, mjd, ncon, idx, drive, tp, st, ct, ws, flags):  # noqa: PLR0913
    """``steps`` of Emulator.physics_step with the loaded drive command.

    flags: [steps done, status, tau clamped (torque limit or drive speed), base contact
    (ncon > 0 after a step)]. Stops early on a state that is non-finite or beyond
    MAX_STATE (status STATUS_DIVERGED) or a singular contact
    system (STATUS_SINGULAR).
    """
    qpos, qvel = mjd.qpos, mjd.qvel
    flags[F_STATUS] = STATUS_OK
    for s in range(steps):
        if drive_torques(qpos, qvel, idx, drive):
            flags[F_CLAMPED] = 1
        if not contact_apply(mp, dp, mjd, idx.sites, drive.qfrc, tp, st, ct, ws):
            flags[F_STEPS] += s
            flags[F_STATUS] = STATUS_SINGULAR
            return
        mj_step2(mp, dp)
        mj_step1(mp, dp)
        if not _finite(qpos, qvel):
            flags[F_STEPS] += s + 1
            flags[F_STATUS] = STATUS_DIVERGED
            return
        if ncon[0]:
            flags[F_NCON] = 1
    flags[F_STEPS] += steps
