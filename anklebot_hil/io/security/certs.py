"""A lab certificate authority and the daemon / operator / observer certificates for Zenoh mTLS.

Zenoh's ``access_control`` binds mTLS peers to subjects by certificate common name
(``cert_common_names``), so the CN *is* the role identity: ``anklebot-daemon``, ``operator-<name>``,
``observer-<name>`` (see ``deploy/zenoh-lab.json5``). Keys are ECDSA P-256; private keys are written
0600 (0640 when ``group_readable``, for the daemon's key read by the ``anklebot`` group under
systemd), certificates 0644.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from anklebot_hil.io.security.credentials import _write_private

DAEMON_CN = "anklebot-daemon"


@dataclass(frozen=True)
class Issued:
    cert: Path
    key: Path


def _name(cn: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "anklebot-hil"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey, mode: int) -> None:
    pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    _write_private(path, pem, mode)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    _write_private(path, cert.public_bytes(serialization.Encoding.PEM), 0o644)


def create_ca(directory: Path, name: str = "anklebot-hil lab CA", days: int = 3650) -> Issued:
    """Self-signed CA (``ca.pem``, ``ca-key.pem`` 0600). Keep ``ca-key.pem`` off the daemon host."""
    directory.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(name))
        .issuer_name(_name(name))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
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
    out = Issued(directory / "ca.pem", directory / "ca-key.pem")
    _write_key(out.key, key, 0o600)
    _write_cert(out.cert, cert)
    return out


def issue(
    ca: Issued,
    cn: str,
    directory: Path,
    *,
    hosts: tuple[str, ...] = ("localhost", "127.0.0.1"),
    days: int = 825,
    not_before: dt.datetime | None = None,
    group_readable: bool = False,
) -> Issued:
    """A leaf certificate ``<cn>.pem`` + ``<cn>-key.pem`` signed by ``ca`` (client and server auth).

    ``hosts`` become subjectAltNames (DNS or IP): the daemon's cert must name the address clients
    connect to. ``not_before`` backdates the validity window (tests use it for an expired cert)."""
    ca_key = serialization.load_pem_private_key(ca.key.read_bytes(), password=None)
    ca_cert = x509.load_pem_x509_certificate(ca.cert.read_bytes())
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise ValueError(f"{ca.key}: expected an EC private key")
    key = ec.generate_private_key(ec.SECP256R1())
    start = not_before or (dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5))
    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(start + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
    )
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    cert = builder.add_extension(
        x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
        critical=False,
    ).sign(ca_key, hashes.SHA256())
    directory.mkdir(parents=True, exist_ok=True)
    out = Issued(directory / f"{cn}.pem", directory / f"{cn}-key.pem")
    _write_key(out.key, key, 0o640 if group_readable else 0o600)
    _write_cert(out.cert, cert)
    return out


def create_lab_pki(
    directory: Path,
    *,
    operators: tuple[str, ...] = ("operator",),
    observers: tuple[str, ...] = ("observer",),
    daemon_hosts: tuple[str, ...] = ("localhost", "127.0.0.1"),
) -> dict[str, Issued]:
    """CA + daemon + one cert per operator/observer name; CNs ``operator-<name>``, ``observer-<name>``."""
    ca = create_ca(directory)
    out = {"ca": ca, DAEMON_CN: issue(ca, DAEMON_CN, directory, hosts=daemon_hosts, group_readable=True)}
    for role, names in (("operator", operators), ("observer", observers)):
        for n in names:
            cn = n if n.startswith(f"{role}-") or n == role else f"{role}-{n}"
            out[cn] = issue(ca, cn, directory, hosts=())
    return out
