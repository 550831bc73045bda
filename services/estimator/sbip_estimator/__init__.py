"""Terrain estimator service."""
