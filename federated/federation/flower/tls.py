"""Certificates and keys for a TLS SuperLink with SuperNode authentication (Python ``cryptography``).

What Flower 1.42 needs, and where each file goes:

| file | made by | used by |
| --- | --- | --- |
| ``ca.crt`` / ``ca.key`` | :func:`certificate_authority` | ``ca.crt``: SuperLink ``--ssl-ca-certfile``, SuperNode ``--root-certificates``, ``flwr`` CLI ``root-certificates``; ``ca.key`` stays with whoever signs |
| ``server.pem`` / ``server.key`` | :func:`server_certificate` | SuperLink ``--ssl-certfile`` / ``--ssl-keyfile``; its SAN names every address vehicles dial |
| ``nodes/<vehicle>`` / ``nodes/<vehicle>.pub`` | :func:`node_key` | SuperNode ``--auth-supernode-private-key`` (OpenSSH private key, EC P-384) / ``flwr supernode register`` (OpenSSH public key) |

:func:`generate` writes a whole folder (only what is missing: an existing CA or key is
kept, never overwritten). Private keys are written with mode 0600.
"""
from __future__ import annotations

import datetime as dt
import ipaddress
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from federated.federation.flower.launch import TLSFiles

CURVE = ec.SECP384R1  # P-384: what Flower's docs use for SuperNode keys (any NIST curve is accepted)
DEFAULT_HOSTS = ("127.0.0.1", "localhost")


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "drivefed"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def certificate_authority(name: str = "drivefed CA", days: float = 365.0,
                          not_before: dt.datetime | None = None) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A self-signed CA: (key, certificate) valid ``days`` from ``not_before`` (default now)."""
    key = ec.generate_private_key(CURVE())
    start = not_before or _now() - dt.timedelta(minutes=5)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(name)).issuer_name(_name(name))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(start + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False, key_agreement=False,
                                     encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _san(hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def server_certificate(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate,
                       hosts: Sequence[str] = DEFAULT_HOSTS, days: float = 365.0,
                       not_before: dt.datetime | None = None) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """The SuperLink's (key, certificate), signed by the CA, its SAN naming ``hosts`` (IPs or
    DNS names: every address a vehicle or the ``flwr`` CLI dials). ``not_before`` in the
    past with a short ``days`` gives an expired certificate."""
    if not hosts:
        raise ValueError("server_certificate needs at least one host (IP address or DNS name) for its SAN")
    key = ec.generate_private_key(CURVE())
    start = not_before or _now() - dt.timedelta(minutes=5)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(hosts[0])).issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(start + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_san(hosts), critical=False)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def node_key() -> ec.EllipticCurvePrivateKey:
    """A SuperNode's EC P-384 key pair (its private key; ``.public_key()`` is what gets registered)."""
    return ec.generate_private_key(CURVE())


def _write(path: Path, data: bytes, private: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as out:
        out.write(data)
    os.replace(tmp, path)


def write_key_pem(path: Path, key: ec.EllipticCurvePrivateKey) -> Path:
    """A TLS private key as unencrypted PKCS#8 PEM, mode 0600 (uvicorn reads it)."""
    _write(Path(path), key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                         serialization.NoEncryption()), private=True)
    return Path(path)


def write_cert_pem(path: Path, cert: x509.Certificate) -> Path:
    _write(Path(path), cert.public_bytes(serialization.Encoding.PEM))
    return Path(path)


def write_node_key(private_path: Path, key: ec.EllipticCurvePrivateKey) -> tuple[Path, Path]:
    """A SuperNode key pair in OpenSSH format: ``private_path`` (0600) and ``private_path.pub``
    (Flower loads them with ``load_ssh_private_key`` / ``load_ssh_public_key``)."""
    private_path = Path(private_path)
    public_path = private_path.with_name(private_path.name + ".pub")
    _write(private_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.OpenSSH,
                                           serialization.NoEncryption()), private=True)
    _write(public_path, key.public_key().public_bytes(serialization.Encoding.OpenSSH,
                                                       serialization.PublicFormat.OpenSSH) + b"\n")
    return private_path, public_path


@dataclass(frozen=True)
class CertFolder:
    """The files of one deployment in ``root`` (layout: the module docstring's table)."""

    root: Path

    @property
    def ca_cert(self) -> Path:
        return self.root / "ca.crt"

    @property
    def ca_key(self) -> Path:
        return self.root / "ca.key"

    @property
    def server_cert(self) -> Path:
        return self.root / "server.pem"

    @property
    def server_key(self) -> Path:
        return self.root / "server.key"

    def node_private_key(self, vehicle: str) -> Path:
        return self.root / "nodes" / vehicle

    def node_public_key(self, vehicle: str) -> Path:
        return self.root / "nodes" / f"{vehicle}.pub"

    @property
    def tls(self) -> TLSFiles:
        """What ``flower-superlink`` needs (:func:`federated.federation.flower.launch.start_superlink`)."""
        return TLSFiles(self.ca_cert, self.server_cert, self.server_key)

    def check(self, vehicles: Sequence[str]) -> None:
        """``FileNotFoundError`` naming the first missing file the deployment needs."""
        needed = [self.ca_cert, self.server_cert, self.server_key]
        needed += [p for v in vehicles for p in (self.node_private_key(v), self.node_public_key(v))]
        for path in needed:
            if not path.is_file():
                raise FileNotFoundError(f"{path}: missing (make it with `python -m federated flower certs`)")


def _load_ca(folder: CertFolder) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = serialization.load_pem_private_key(folder.ca_key.read_bytes(), None)
    return key, x509.load_pem_x509_certificate(folder.ca_cert.read_bytes())


def generate(root: Path, vehicles: Sequence[str], hosts: Sequence[str] = DEFAULT_HOSTS,
             days: float = 365.0) -> CertFolder:
    """Write whatever of CA, server certificate (SAN = ``hosts``) and one key pair per vehicle
    is missing in ``root``; existing files are kept (a CA needs its key to sign a new
    server certificate: ``ca.key`` missing beside an existing ``ca.crt`` is an error)."""
    folder = CertFolder(Path(root))
    if folder.ca_cert.exists() != folder.ca_key.exists():
        raise FileNotFoundError(f"{folder.root}: ca.crt and ca.key go together; one of them is missing")
    if not folder.ca_cert.exists():
        ca_key, ca_cert = certificate_authority(days=days)
        write_key_pem(folder.ca_key, ca_key)
        write_cert_pem(folder.ca_cert, ca_cert)
    if not (folder.server_cert.exists() and folder.server_key.exists()):
        ca_key, ca_cert = _load_ca(folder)
        key, cert = server_certificate(ca_key, ca_cert, hosts, days=days)
        write_key_pem(folder.server_key, key)
        write_cert_pem(folder.server_cert, cert)
    for vehicle in vehicles:
        if not (folder.node_private_key(vehicle).exists() and folder.node_public_key(vehicle).exists()):
            write_node_key(folder.node_private_key(vehicle), node_key())
    return folder


def server_hosts(cert_path: Path) -> list[str]:
    """The addresses a server certificate's SAN names (IPs and DNS names)."""
    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] + san.get_values_for_type(x509.DNSName)
