"""Who may talk on a stack's bus: identities, mutual TLS and access rules (docs/security.md).

Every process of a secured stack has an identity, the common name of an X.509
certificate signed by the stack's own certificate authority (made per stack: per run of
``sbip up``, or once with ``sbip certs DIR`` for a deployment across hosts). Its Zenoh
session talks TLS only (``tcp/`` endpoints become ``tls/``) with mutual authentication:
a peer without a certificate of this CA cannot connect, and each side knows the other's
identity. Zenoh's access control, deny by default, then lets each identity publish only
what its manifest declares it writes (``sbip.runtime.manifest``) and subscribe only to what it
reads; every node applies the same rules to every peer, so a message from the wrong
identity is dropped by the receiver, and a subscription to an undeclared key is never
served.

Why not Zenoh's user/password authentication: it authenticates only the side that opens
a connection, so in the stack's peer mesh half of the links carry no identity and a
deny-by-default rule set either blocks them or must trust them. Mutual TLS gives both
sides an identity on every link, on loopback and across hosts alike.

A process finds its credentials in the folder named by ``SBIP_CREDENTIALS``; its identity
is ``SBIP_IDENTITY``, else its bus name if the folder has a certificate of that name,
else ``observer`` (read-only), else the folder's only identity. Without
``SBIP_CREDENTIALS`` a session is open as before, and may listen on loopback only
(``SBIP_SECURITY=off`` lifts that).

The pieces: ``sbip.runtime.access_rules`` generates the rules, ``sbip.runtime.credentials``
writes a stack's folder (CA, identities, rules), ``sbip.runtime.certs_command`` is
``sbip certs``; this module picks a session's identity and makes a run's environment.
"""

from __future__ import annotations

import ipaddress
import json
import os
import shutil
import stat
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sbip.runtime.credentials import ACCESS_FILE, CA_CERT, STACK_FILE, create_credentials
from sbip.runtime.manifest import stack_manifests

CREDENTIALS_ENV = "SBIP_CREDENTIALS"
IDENTITY_ENV = "SBIP_IDENTITY"
SECURITY_ENV = "SBIP_SECURITY"  # "off": an open session may listen on any interface
READ_ONLY = "observer"


class SecurityError(RuntimeError):
    """Credentials are missing, unreadable, unsafe or for another stack."""


# ---- a session's identity ------------------------------------------------------------


@dataclass(frozen=True)
class Identity:
    """The credentials one Zenoh session uses."""

    name: str
    namespace: str
    ca: Path
    cert: Path
    key: Path
    access: dict[str, Any]

    def tls(self) -> dict[str, Any]:
        """Zenoh ``transport/link/tls``: this identity in both roles, peers verified
        against the stack CA. The identity is the certificate's common name, so the
        peer's host name is not checked (the rules bind rights to identities)."""
        return {
            "root_ca_certificate": str(self.ca),
            "listen_private_key": str(self.key),
            "listen_certificate": str(self.cert),
            "enable_mtls": True,
            "connect_private_key": str(self.key),
            "connect_certificate": str(self.cert),
            "verify_name_on_connect": False,
        }


def _check_private(path: Path) -> None:
    if not path.is_file():
        raise SecurityError(f"{path} is missing")
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise SecurityError(
            f"{path} is readable by others (mode {mode:04o}): chmod 600 {path}, or make new "
            "credentials with 'sbip certs DIR'"
        )


def _pick_identity(directory: Path, name: str | None, environ: Mapping[str, str]) -> str:
    wanted = environ.get(IDENTITY_ENV)
    if wanted:
        return wanted
    if name and (directory / f"{name}.pem").is_file():
        return name
    if (directory / f"{READ_ONLY}.pem").is_file():
        return READ_ONLY
    found = sorted(p.stem for p in directory.glob("*.pem") if p.name != CA_CERT)
    if len(found) == 1:
        return found[0]
    raise SecurityError(f"no identity for {name!r} in {directory} (set {IDENTITY_ENV})")


def load_identity(
    directory: Path, name: str | None, namespace: str, environ: Mapping[str, str] | None = None
) -> Identity:
    """The identity a session named ``name`` in ``namespace`` uses from ``directory``
    (``SBIP_IDENTITY`` of ``environ``, default the process environment, first)."""
    directory = Path(directory)
    if not (directory / STACK_FILE).is_file():
        raise SecurityError(
            f"{CREDENTIALS_ENV}={directory} holds no stack credentials (make them with "
            "'sbip certs DIR')"
        )
    info = json.loads((directory / STACK_FILE).read_text())
    stack_ns = info["namespace"]
    if namespace != stack_ns and not namespace.startswith(stack_ns + "/"):
        raise SecurityError(
            f"the credentials in {directory} are for namespace {stack_ns!r}, not {namespace!r}"
        )
    ident = _pick_identity(directory, name, os.environ if environ is None else environ)
    key = directory / f"{ident}.key"
    for path in (key, directory / ACCESS_FILE):
        _check_private(path)
    return Identity(
        name=ident,
        namespace=stack_ns,
        ca=directory / CA_CERT,
        cert=directory / f"{ident}.pem",
        key=key,
        access=json.loads((directory / ACCESS_FILE).read_text()),
    )


def _is_loopback(endpoint: str) -> bool:
    """Whether a ``proto/host:port`` endpoint is on the loopback interface."""
    address = endpoint.split("/", 1)[-1].split("#", 1)[0]
    host = address.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def session_identity(
    namespace: str,
    name: str | None,
    endpoints: Iterable[str],
    environ: Mapping[str, str] | None = None,
) -> Identity | None:
    """The identity of a session from the environment (``environ``, default the
    process's), None for an open session.

    An open session (no ``SBIP_CREDENTIALS``) may listen on and connect to loopback only,
    unless ``SBIP_SECURITY=off``: across hosts the stack is secured or explicitly not.
    """
    environ = os.environ if environ is None else environ
    directory = environ.get(CREDENTIALS_ENV)
    if directory:
        return load_identity(Path(directory), name, namespace, environ)
    exposed = [ep for ep in endpoints if not _is_loopback(ep)]
    if exposed and environ.get(SECURITY_ENV, "").lower() != "off":
        raise SecurityError(
            f"endpoint {', '.join(exposed)} is not loopback and there are no credentials: "
            f"set {CREDENTIALS_ENV} to a folder made by 'sbip certs DIR' (mutual TLS; or "
            f"{SECURITY_ENV}=off to run open)"
        )
    return None


def secure_endpoints(endpoints: Iterable[str]) -> list[str]:
    """``tcp/`` endpoints as ``tls/`` (a secured session talks TLS only)."""
    return ["tls/" + ep[4:] if ep.startswith("tcp/") else ep for ep in endpoints]


# ---- sbip up ---------------------------------------------------------------------------


def stack_environment(
    cfg: dict[str, Any], env: dict[str, str], log_dir: Path | None, quiet: bool = False
) -> dict[str, str]:
    """The environment of a stack's processes: with ``[security] enabled`` (the default),
    ``SBIP_CREDENTIALS`` names this run's credentials (made now in ``log_dir/credentials``,
    or a temporary folder, unless the caller's environment already names a folder);
    without, no credentials at all."""
    env = dict(env)
    sec = cfg["security"]
    if not sec["enabled"]:
        env.pop(CREDENTIALS_ENV, None)
        return env
    if env.get(CREDENTIALS_ENV):
        return env
    from sbip.runtime.launcher import backend_service

    if log_dir is not None:
        directory = Path(log_dir) / "credentials"
        shutil.rmtree(directory, ignore_errors=True)
    else:
        directory = Path(tempfile.mkdtemp(prefix="sbip-credentials-"))
    namespace = os.environ.get("SBIP_NAMESPACE") or cfg["bus"]["namespace"]
    create_credentials(
        directory,
        namespace,
        stack_manifests(backend_service(cfg)),
        days=float(sec["cert_days"]),
    )
    env[CREDENTIALS_ENV] = str(directory)
    if not quiet:
        print(
            f"sbip up: secured bus (mutual TLS, access rules); this run's credentials: "
            f"{directory} (SBIP_CREDENTIALS={directory} sbip echo KEY)",
            flush=True,
        )
    return env
