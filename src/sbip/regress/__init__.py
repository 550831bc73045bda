"""``sbip regress``: re-run a service on a recording, offline or live."""
