"""The configuration: typed sections (the one home of every default) and the layered
resolution of a run's config."""
