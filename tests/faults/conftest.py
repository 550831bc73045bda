"""The fault suite's report: every test says what fault it caused, what the stack should
do, and what it observed (with the measured numbers). ``tools/fault_table.py`` runs the
suite and prints these rows as a table."""

import json
import os

import pytest


@pytest.fixture
def fault_report(request):
    """Call ``fault_report(fault, expected, observed)`` once the observation is asserted."""
    path = os.environ.get("SBIP_FAULT_REPORT")

    def _report(fault: str, expected: str, observed: str) -> None:
        if path:
            with open(path, "a") as f:
                row = {
                    "test": request.node.name,
                    "fault": fault,
                    "expected": expected,
                    "observed": observed,
                }
                f.write(json.dumps(row) + "\n")

    return _report
