"""Frozen copy of the planner core as of commit 70354c0 (before the lean hot path).

The test oracle for the fast path: ``tests/test_fast_path.py`` runs it side by side with
``sbip_planner`` and requires identical plans. Not shipped, not to be edited.
"""
