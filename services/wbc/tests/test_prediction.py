"""Latency compensation: the realtime WBC plans for the state predicted by its delay."""

import numpy as np
import pinocchio as pin
from sbip_wbc.node import WbcTicker

from sbip.config.layers import resolve


def test_prediction_equals_planning_on_the_predicted_state():
    h = 0.01
    base = resolve("anymal_c", "rigid", overrides={"mode": "realtime"})
    cfg_pred = resolve(
        "anymal_c", "rigid", overrides={"mode": "realtime", "wbc": {"state_prediction_realtime": h}}
    )
    cfg_none = resolve(
        "anymal_c",
        "rigid",
        overrides={"mode": "realtime", "wbc": {"state_prediction_realtime": 0.0}},
    )
    pred = WbcTicker(cfg_pred)
    ref = WbcTicker(cfg_none, pred.robot)
    rng = np.random.default_rng(3)
    q = pred.robot.q_standing.copy()
    v = np.zeros(18)
    state = {"robot": "anymal_c", "q": q, "v": v}
    # First tick: no solved accelerations yet, so no prediction: both agree.
    np.testing.assert_allclose(
        pred.tick(0, state, None, None)["tau"], ref.tick(0, state, None, None)["tau"], atol=1e-9
    )
    a = pred.last.v_dot.copy()
    v2 = rng.normal(0.0, 0.05, 18)
    state2 = {"robot": "anymal_c", "q": q, "v": v2}
    tau_pred = pred.tick(5_000_000, state2, None, None)["tau"]
    q_h = pin.integrate(pred.robot.model, q, v2 * h + 0.5 * a * h * h)
    tau_ref = ref.tick(
        5_000_000 + int(h * 1e9), {"robot": "anymal_c", "q": q_h, "v": v2 + a * h}, None, None
    )["tau"]
    np.testing.assert_allclose(tau_pred, tau_ref, atol=1e-9)
    # And the prediction matters: planning on the raw state gives other torques.
    assert (
        np.abs(tau_pred - WbcTicker(cfg_none, pred.robot).tick(0, state2, None, None)["tau"]).max()
        > 1e-3
    )
    assert base["wbc"]["state_prediction"] == 0.0  # lockstep default: no compensation
