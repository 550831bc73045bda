"""SBIP / LIP MPC motion planner service."""
