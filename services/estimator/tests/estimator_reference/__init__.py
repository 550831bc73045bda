"""Frozen copy of the estimator core as of commit 70354c0 (before the lean hot path).

The test oracle for the fast path: ``tests/test_fast_path.py`` runs it side by side with
``sbip_estimator`` and requires identical estimates. Not shipped, not to be edited.
"""
