"""Leg kinematics and foot forces from the encoders and measured torques (Pinocchio, the
URDF the emulator is built from).

The base is put at the origin with the estimated orientation, so frame placements are
the feet relative to the base in world-aligned axes; the filter wants them in the base
frame (R^T of those). Foot forces: the joint rows of M v_dot + h = S^T tau + sum J_i^T f_i,
quasi-static (the legs' own M v_dot neglected), give per leg J_leg^T f_i = h_leg - tau_leg
with J_leg the 3 x 3 block of the foot's world-aligned linear Jacobian over its own joints.
"""

from __future__ import annotations

import numpy as np

from sbip.model.robot_model import RobotModel
from sbip_state.core import FootMeasurements
from sbip_state.kernels import foot_measurements, matrix_to_quat


class LegKinematics:
    """Per-tick foot positions, velocities, their covariances and forces.

    Args:
        robot: the Pinocchio model with named feet.
        encoder_std: joint position noise [rad].
        encoder_velocity_std: joint velocity noise [rad/s].
        gyro_std: gyroscope noise [rad/s] (enters the foot velocity through omega x r).
    """

    def __init__(
        self, robot: RobotModel, encoder_std: float, encoder_velocity_std: float, gyro_std: float
    ) -> None:
        import pinocchio as pin

        self._pin = pin
        self.model = robot.model
        self.data = self.model.createData()
        self.frames = robot.foot_frame_ids
        self.n = len(self.frames)
        self.nj = self.model.nv - 6
        # The velocity columns of each foot's own leg joints (those supporting its frame).
        self.leg_columns = []
        for fid in self.frames:
            joint = self.model.frames[fid].parentJoint
            cols = [
                self.model.joints[j].idx_v - 6
                for j in self.model.supports[joint]
                if j > 1  # 0 universe, 1 the free flyer
            ]
            if len(cols) != 3:
                raise ValueError(
                    f"foot {self.model.frames[fid].name} is on {len(cols)} joints, expected 3"
                )
            self.leg_columns.append(np.array(cols))
        self.var_q = encoder_std**2
        self.var_dq = encoder_velocity_std**2
        self.var_gyro = gyro_std**2
        self._columns = np.array(self.leg_columns, dtype=np.int64)
        self._q = np.zeros(self.model.nq)
        self._v = np.zeros(self.model.nv)
        self._jacobians = np.zeros((self.n, 3, self.model.nv))
        self._translations = np.zeros((self.n, 3))
        self._lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def measure(
        self,
        rotation: np.ndarray,
        velocity_in_base: np.ndarray,
        gyro: np.ndarray,
        joint_q: np.ndarray,
        joint_v: np.ndarray,
        tau: np.ndarray,
        acceleration: np.ndarray | None = None,
    ) -> FootMeasurements:
        """Foot measurements at base orientation ``rotation`` (base to world), base velocity
        [m/s] and gyro [rad/s] in the base frame (for the velocity-dependent torques).
        ``acceleration``: the generalized acceleration [nv] (Pinocchio convention) whose
        inertial torques are removed before the forces are solved for (None: quasi-static).
        Arrays: float64, C-contiguous (the node's own buffers)."""
        pin = self._pin
        q, v = self._q, self._v
        q[0:3] = 0.0
        q[3:7] = matrix_to_quat(rotation)
        q[7:] = joint_q
        v[0:3] = velocity_in_base
        v[3:6] = gyro
        v[6:] = joint_v
        # One kinematics pass (joint placements and Jacobians); the inverse dynamics make
        # their own; per foot only its Jacobian and placement (not all ~150 frames).
        pin.computeJointJacobians(self.model, self.data, q)
        if acceleration is None:
            h = pin.nonLinearEffects(self.model, self.data, q, v)[6:]
        else:
            h = pin.rnea(self.model, self.data, q, v, acceleration)[6:]
        jac, trans = self._jacobians, self._translations
        for i, fid in enumerate(self.frames):
            jac[i] = pin.getFrameJacobian(self.model, self.data, fid, self._lwa)[0:3]
            trans[i] = pin.updateFramePlacement(self.model, self.data, fid).translation
        n = self.n
        out = FootMeasurements(
            np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3, 3)),
            np.empty((n, 3)),
        )  # fmt: skip
        foot_measurements(
            rotation, jac, trans, self._columns, gyro, joint_v, h, tau, self.var_q,
            self.var_dq, self.var_gyro, out.position, out.position_cov, out.velocity,
            out.velocity_cov, out.force,
        )  # fmt: skip
        return out
