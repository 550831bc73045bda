"""The state estimator as it was before the lean tick (frozen copy of ``sbip_state.core``,
``kinematics``, ``lie`` and ``node`` at 3427f23): the reference that
``tests/test_fast_path.py`` compares the service's tick with. Do not edit."""
