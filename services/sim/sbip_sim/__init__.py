"""MuJoCo hardware emulator service."""
