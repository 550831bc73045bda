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
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import shutil
import stat
import sys
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sbip.runtime.manifest import Manifest, stack_manifests

CREDENTIALS_ENV = "SBIP_CREDENTIALS"
IDENTITY_ENV = "SBIP_IDENTITY"
SECURITY_ENV = "SBIP_SECURITY"  # "off": an open session may listen on any interface

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
ACCESS_FILE = "access.json"
STACK_FILE = "stack.json"
READ_ONLY = "observer"
# The identity of ``sbip router``: a trusted forwarder. Its links carry every identity's
# traffic, so its peers allow it everything in the namespace, and it applies every
# identity's rules to the clients it serves (the enforcement point across hosts).
ROUTER = "router"

# Messages every authenticated peer may exchange on the namespace: telling a peer what
# one subscribes to (the receiver's rules decide whether to serve it) and liveliness.
_DECLARATIONS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_LIVELINESS = ["liveliness_token", "liveliness_query", "declare_liveliness_subscriber", "reply"]
_PUT = ["put", "delete", "query"]


class SecurityError(RuntimeError):
    """Credentials are missing, unreadable, unsafe or for another stack."""


# ---- access rules ------------------------------------------------------------------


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


# ---- credential files --------------------------------------------------------------


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` readable by the owner only (0600), replacing any older file."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _private_dir(path: Path) -> None:
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)


def _ca(days: float, directory: Path):
    """The stack CA: the existing one of ``directory`` if its key is there, else new."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    if (directory / CA_KEY).is_file() and (directory / CA_CERT).is_file():
        key = serialization.load_pem_private_key((directory / CA_KEY).read_bytes(), None)
        cert = x509.load_pem_x509_certificate((directory / CA_CERT).read_bytes())
        return key, cert
    now = datetime.datetime.now(datetime.UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name(
        [x509.NameAttribute(NameOID.COMMON_NAME, f"sbip stack CA {os.urandom(4).hex()}")]
    )
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _identity_cert(name: str, ca_key, ca_cert, days: float, hosts: Iterable[str]):
    """A key pair and certificate with common name ``name``, for both TLS roles."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    alt: list[x509.GeneralName] = [x509.DNSName("localhost")]
    for host in ("127.0.0.1", "::1", *hosts):
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            alt.append(x509.DNSName(host))
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def create_credentials(
    directory: Path,
    namespace: str,
    manifests: dict[str, Manifest],
    identities: Iterable[str] | None = None,
    hosts: Iterable[str] = (),
    days: float = 30.0,
    keep_ca_key: bool = False,
    split: bool = False,
) -> Path:
    """Write a stack's credentials into ``directory`` (0700; every file 0600).

    ``directory`` gets the CA certificate, the access rules for ``namespace`` generated
    from ``manifests``, and a key and certificate per identity (``identities``, default
    every manifest). ``keep_ca_key`` keeps the CA's private key so that identities can be
    added later (``sbip certs DIR --identity NAME``); without it nobody can mint another
    identity for this stack. ``split``: one sub-folder per identity holding only its own
    key (what each container mounts).
    """
    from cryptography.hazmat.primitives import serialization

    directory = Path(directory)
    _private_dir(directory)
    names = sorted(identities) if identities is not None else sorted({*manifests, ROUTER})
    ca_key, ca_cert = _ca(days, directory)
    ca_pem = ca_cert.public_bytes(serialization.Encoding.PEM)
    access = json.dumps(access_control(namespace, manifests), indent=1).encode()
    info = json.dumps({"namespace": namespace, "identities": sorted(manifests)}).encode()
    common = {CA_CERT: ca_pem, ACCESS_FILE: access, STACK_FILE: info}
    for name in names:
        key, cert = _identity_cert(name, ca_key, ca_cert, days, hosts)
        key_pem = key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
        target = directory / name if split else directory
        _private_dir(target)
        _write_private(target / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM))
        _write_private(target / f"{name}.key", key_pem)
        if split:
            for fname, data in common.items():
                _write_private(target / fname, data)
    for fname, data in common.items():
        _write_private(directory / fname, data)
    if keep_ca_key:
        _write_private(
            directory / CA_KEY,
            ca_key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            ),
        )
    else:
        (directory / CA_KEY).unlink(missing_ok=True)
    return directory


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


# ---- sbip up and sbip certs ------------------------------------------------------------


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


def main(argv: list[str] | None = None) -> int:
    """``sbip certs DIR``: credentials for a stack (for hosts or containers)."""
    from sbip.cli.args import add_common_args, config_from_args
    from sbip.runtime.launcher import backend_service

    p = argparse.ArgumentParser(
        prog="sbip certs",
        description="Make a stack's credentials: a CA, one key and certificate per identity "
        "(mutual TLS) and the access rules generated from the manifests (docs/security.md).",
        epilog="example: sbip certs /etc/sbip/robot1 --namespace sbip/robot1 --keep-ca-key; "
        "then SBIP_CREDENTIALS=/etc/sbip/robot1 sbip up ... The stack's flags (--namespace, "
        "--config, ...) select it as for sbip up; other flags are ignored, so a container "
        "can pass its service's command line.",
    )
    p.add_argument("dir", help="output folder (created 0700, files 0600)")
    p.add_argument(
        "--identity",
        action="append",
        default=None,
        help="make only this identity (repeatable; needs the CA key of an earlier "
        "--keep-ca-key run to add to a stack)",
    )
    p.add_argument(
        "--host",
        action="append",
        default=[],
        help="a host name or address the certificates name (besides loopback)",
    )
    p.add_argument("--days", type=float, default=None, help="validity (default config)")
    p.add_argument("--keep-ca-key", action="store_true", help="keep ca.key to add identities")
    p.add_argument("--split", action="store_true", help="one sub-folder per identity")
    p.add_argument("--quiet", action="store_true", help="no summary line")
    add_common_args(p)
    args, _ = p.parse_known_args(argv)
    cfg = config_from_args(args)
    namespace = args.namespace or os.environ.get("SBIP_NAMESPACE") or cfg["bus"]["namespace"]
    manifests = stack_manifests(backend_service(cfg))
    directory = Path(args.dir)
    if args.identity and not (directory / CA_KEY).is_file():
        print(
            f"sbip certs: {directory / CA_KEY} is missing: cannot add identities", file=sys.stderr
        )
        return 2
    days = args.days if args.days is not None else float(cfg["security"]["cert_days"])
    extra = {n: Manifest(n, (), ()) for n in args.identity or [] if n not in manifests}
    if extra:
        print(
            f"sbip certs: {', '.join(extra)}: no manifest, so no rights (a hardware adapter "
            "takes the backend's identity: --identity "
            f"{backend_service(cfg)})",
            file=sys.stderr,
        )
    create_credentials(
        directory,
        namespace,
        {**manifests, **extra},
        identities=args.identity,
        hosts=args.host,
        days=days,
        keep_ca_key=args.keep_ca_key or bool(args.identity),
        split=args.split,
    )
    if not args.quiet:
        names = ", ".join(sorted(args.identity or {*manifests, ROUTER}))
        print(f"sbip certs: {directory}: namespace {namespace!r}, identities {names}")
    return 0
