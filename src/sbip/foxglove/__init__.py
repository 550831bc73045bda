"""Foxglove: the live bridge, the export of recordings, the scene and the layout."""
