"""Recordings: the recorder, reading and repairing MCAP files, replay and ``sbip info``."""
