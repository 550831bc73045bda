"""A stack's credentials on disk: its own certificate authority, a key and certificate
per identity (mutual TLS) and the access rules, in a folder readable by its owner only
(docs/security.md).

Made per run of ``sbip up`` (``sbip.runtime.security.stack_environment``) or once with
``sbip certs DIR`` (``sbip.runtime.certs_command``) for a deployment across hosts; read by
every secured session (``sbip.runtime.security.load_identity``).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from collections.abc import Iterable
from pathlib import Path

from sbip.runtime.access_rules import ROUTER, access_control
from sbip.runtime.manifest import Manifest

# The files of a credentials folder (besides NAME.pem and NAME.key per identity).
CA_CERT = "ca.pem"
CA_KEY = "ca.key"
ACCESS_FILE = "access.json"
STACK_FILE = "stack.json"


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
