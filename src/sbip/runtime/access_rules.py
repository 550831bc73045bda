"""The access rules of a secured stack: Zenoh ``access_control``, deny by default,
generated from the identities' manifests (docs/security.md).

Every node applies the same rules to every peer, identified by the common name of its
certificate (``sbip.runtime.security``): an identity may publish only what its manifest
declares it writes and subscribe only to what it reads.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from sbip.runtime.manifest import Manifest

# The identity of ``sbip router``: a trusted forwarder. Its links carry every identity's
# traffic, so its peers allow it everything in the namespace, and it applies every
# identity's rules to the clients it serves (the enforcement point across hosts).
ROUTER = "router"

# Messages every authenticated peer may exchange on the namespace: telling a peer what
# one subscribes to (the receiver's rules decide whether to serve it) and liveliness.
_DECLARATIONS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_LIVELINESS = ["liveliness_token", "liveliness_query", "declare_liveliness_subscriber", "reply"]
_PUT = ["put", "delete", "query"]


def _keys(namespace: str, rel: Iterable[str]) -> list[str]:
    return [f"{namespace}/{k}" for k in rel]


def access_control(namespace: str, manifests: dict[str, Manifest]) -> dict[str, Any]:
    """Zenoh ``access_control`` config, deny by default, from the identities' manifests.

    Each node applies it to its peers, identified by certificate common name: ingress
    ``put`` from identity I only on what I writes; egress ``put`` to I only on what I
    reads; ingress subscriber declarations from I only on what I reads; I's liveliness
    token only as ``alive/I``.
    """
    rules: list[dict[str, Any]] = [
        {
            "id": "declarations-out",
            "messages": _DECLARATIONS,
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [f"{namespace}/**"],
        },
        {
            "id": "liveliness-out",
            "messages": _LIVELINESS,
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [f"{namespace}/alive/*"],
        },
        {
            "id": "liveliness-in",
            "messages": ["liveliness_query", "declare_liveliness_subscriber", "reply"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [f"{namespace}/alive/*"],
        },
    ]
    subjects, policies = [], []
    for name, m in sorted(manifests.items()):
        own = ["declarations-out", "liveliness-out", "liveliness-in"]
        if m.writes:
            rules.append(_rule(f"{name}-put-in", ["put"], "ingress", _keys(namespace, m.writes)))
            own.append(f"{name}-put-in")
        if m.reads:
            rules.append(_rule(f"{name}-put-out", ["put"], "egress", _keys(namespace, m.reads)))
            rules.append(
                _rule(
                    f"{name}-sub-in", ["declare_subscriber"], "ingress", _keys(namespace, m.reads)
                )
            )
            own += [f"{name}-put-out", f"{name}-sub-in"]
        if m.liveliness:
            rules.append(
                _rule(
                    f"{name}-token-in",
                    ["liveliness_token"],
                    "ingress",
                    [f"{namespace}/alive/{name}"],
                )
            )
            own.append(f"{name}-token-in")
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": own, "subjects": [name]})
    everything = _PUT + _DECLARATIONS + _LIVELINESS
    rules += [
        _rule(f"{ROUTER}-in", everything, "ingress", [f"{namespace}/**"]),
        _rule(f"{ROUTER}-out", everything, "egress", [f"{namespace}/**"]),
    ]
    subjects.append({"id": ROUTER, "cert_common_names": [ROUTER]})
    policies.append(
        {"id": ROUTER, "rules": [f"{ROUTER}-in", f"{ROUTER}-out"], "subjects": [ROUTER]}
    )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _rule(rule_id: str, messages: list[str], flow: str, keys: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": messages,
        "flows": [flow],
        "permission": "allow",
        "key_exprs": keys,
    }
