"""The stack's runtime: the Zenoh bus, the service node shell, messages, manifests,
security and the launcher."""
