"""Hierarchical-QP whole-body controller service."""
