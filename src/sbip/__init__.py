"""Shared runtime of the soft-contact locomotion stack (SBIP).

Holds what every service needs and nothing service-specific: configuration, message
schemas and codec, the Zenoh bus, lockstep timing, status, the recorder, the launcher and
the command line tool.
"""

__version__ = "0.1.0"
