"""A small certificate authority for a team without a PKI (``amrd certs``), and the checks
``check-config`` runs on the files ``bus.tls`` names.

Layout of a certificate folder (what ``amrd certs init DIR`` / ``issue DIR NAME`` write):

    ca.pem, ca.key          the CA (keep ca.key off the robot once the certificates are issued)
    robot.pem, robot.key    the daemon's certificate (server and client auth; SANs: localhost,
                            127.0.0.1, ::1, this host's name and any --host given)
    NAME.pem, NAME.key      a client: common name NAME, its role in the organizational unit

Zenoh's access control matches a remote session by its certificate's common name
(``cert_common_names``); the role written into the certificate's OU is what ``amrd sim --secure``
reads to build the access map, and what ``amrd certs list`` prints. Keys are ECDSA P-256
(rustls, zenoh's TLS stack, accepts them), PKCS#8 PEM, mode 0600.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
import socket
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from amrd.fsutil import atomic_write_bytes

CA_NAME = "ca"
ROBOT_NAME = "robot"
ROLES = ("viewer", "operator", "admin")
_RESERVED = {CA_NAME, ROBOT_NAME}
CA_DAYS = 3650
CERT_DAYS = 825  # the longest lifetime browsers accept for a leaf; renew with `amrd certs issue`


class PkiError(ValueError):
    """A certificate, key or certificate folder is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class CertInfo:
    path: Path
    common_name: str
    role: str  # the organizational unit ("" when absent)
    not_after: _dt.datetime
    is_ca: bool


def _now() -> _dt.datetime:
    return _dt.datetime.now(_dt.UTC)


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _write_pair(folder: Path, name: str, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> tuple[Path, Path]:
    key_path, cert_path = folder / f"{name}.key", folder / f"{name}.pem"
    atomic_write_bytes(key_path, _key_pem(key), mode=0o600)
    atomic_write_bytes(cert_path, cert.public_bytes(serialization.Encoding.PEM), mode=0o644)
    return cert_path, key_path


def _check_name(name: str) -> None:
    if not name or len(name) > 64 or not all(c.isalnum() or c in "-_." for c in name) or name.startswith("."):
        raise PkiError(f"certificate name {name!r}: letters, digits, '-', '_', '.' only, 1..64 characters")


def _leaf(common_name: str, role: str, public_key: ec.EllipticCurvePublicKey, ca_cert: x509.Certificate,
          ca_key: ec.EllipticCurvePrivateKey, *, server: bool, hosts: list[str], days: int) -> x509.Certificate:
    attrs = [x509.NameAttribute(NameOID.COMMON_NAME, common_name)]
    if role:
        attrs.append(x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role))
    now = _now()
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name(attrs))
               .issuer_name(ca_cert.subject)
               .public_key(public_key)
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - _dt.timedelta(minutes=5))
               .not_valid_after(now + _dt.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, content_commitment=False,
                                            data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                            crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
               .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]
                                                    + ([ExtendedKeyUsageOID.SERVER_AUTH] if server else [])), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    sans: list[x509.GeneralName] = [x509.DNSName(common_name)] if not server else []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return builder.sign(ca_key, hashes.SHA256())


def init_ca(folder: str | os.PathLike[str], *, hosts: list[str] | None = None, force: bool = False,
            days: int = CA_DAYS) -> list[Path]:
    """Write ``ca.pem``/``ca.key`` and ``robot.pem``/``robot.key`` into ``folder``; the files written."""
    folder = Path(folder)
    if not force and (folder / f"{CA_NAME}.key").exists():
        raise PkiError(f"{folder / (CA_NAME + '.key')} exists: refusing to replace a CA (every certificate it issued "
                       "would stop working); use --force to start over")
    folder.mkdir(parents=True, exist_ok=True)
    key = _new_key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "amrd CA")])
    now = _now()
    ca = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
          .serial_number(x509.random_serial_number())
          .not_valid_before(now - _dt.timedelta(minutes=5)).not_valid_after(now + _dt.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, content_commitment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                       crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
          .sign(key, hashes.SHA256()))
    written = list(_write_pair(folder, CA_NAME, ca, key))
    robot_hosts = ["localhost", "127.0.0.1", "::1", socket.gethostname()] + list(hosts or [])
    robot_key = _new_key()
    robot = _leaf(ROBOT_NAME, "", robot_key.public_key(), ca, key, server=True,
                  hosts=list(dict.fromkeys(robot_hosts)), days=min(days, CERT_DAYS))
    written += _write_pair(folder, ROBOT_NAME, robot, robot_key)
    return written


def _load_ca(folder: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    ca = load_certificate(folder / f"{CA_NAME}.pem")
    key = load_private_key(folder / f"{CA_NAME}.key")
    if not isinstance(key, ec.EllipticCurvePrivateKey) or _spki(key.public_key()) != _spki(ca.public_key()):
        raise PkiError(f"{folder / (CA_NAME + '.key')} is not the key of {folder / (CA_NAME + '.pem')}")
    return ca, key


def issue(folder: str | os.PathLike[str], name: str, role: str, *, days: int = CERT_DAYS) -> list[Path]:
    """Write ``NAME.pem``/``NAME.key`` signed by the CA in ``folder``, role ``role`` in the OU."""
    folder = Path(folder)
    _check_name(name)
    if name in _RESERVED:
        raise PkiError(f"{name!r} is reserved for the CA and the robot's own certificate")
    if role not in ROLES:
        raise PkiError(f"role {role!r}: one of {', '.join(ROLES)}")
    ca, ca_key = _load_ca(folder)
    key = _new_key()
    cert = _leaf(name, role, key.public_key(), ca, ca_key, server=False, hosts=[], days=days)
    return list(_write_pair(folder, name, cert, key))


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise PkiError(f"{path}: file not found") from None
    except OSError as exc:
        raise PkiError(f"{path}: cannot read: {exc.strerror}") from None


def load_certificate(path: str | os.PathLike[str]) -> x509.Certificate:
    path = Path(path)
    data = _read(path)
    try:
        return x509.load_pem_x509_certificate(data)
    except ValueError as exc:
        raise PkiError(f"{path}: not a PEM certificate ({exc})") from None


def load_private_key(path: str | os.PathLike[str]) -> object:
    path = Path(path)
    data = _read(path)
    try:
        return serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise PkiError(f"{path}: not an unencrypted PEM private key ({exc})") from None


def describe(path: str | os.PathLike[str]) -> CertInfo:
    cert = load_certificate(path)
    cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    ou = cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)
    try:
        is_ca = bool(cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca)
    except x509.ExtensionNotFound:
        is_ca = False
    return CertInfo(Path(path), str(cn[0].value) if cn else "", str(ou[0].value) if ou else "",
                    cert.not_valid_after_utc, is_ca)


def _spki(public_key: object) -> bytes:
    return public_key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)  # type: ignore[attr-defined]


def _signed_by(cert: x509.Certificate, ca: x509.Certificate) -> bool:
    try:
        cert.verify_directly_issued_by(ca)
        return True
    except (ValueError, TypeError, InvalidSignature):
        return False


def check_tls_files(ca_file: str, cert_file: str, key_file: str, *, now: _dt.datetime | None = None) -> list[str]:
    """Every problem with a (CA, certificate, key) triple, one line each; empty when usable.

    Checks: each file exists and parses, the key is the certificate's, the certificate is signed
    by the CA, and neither is expired or not yet valid.
    """
    now = now or _now()
    problems: list[str] = []
    ca: x509.Certificate | None = None
    cert: x509.Certificate | None = None
    key: object = None
    try:
        ca = load_certificate(ca_file)
    except PkiError as exc:
        problems.append(f"root_ca_file: {exc}")
    try:
        cert = load_certificate(cert_file)
    except PkiError as exc:
        problems.append(f"cert_file: {exc}")
    try:
        key = load_private_key(key_file)
    except PkiError as exc:
        problems.append(f"key_file: {exc}")
    for label, c in (("root_ca_file", ca), ("cert_file", cert)):
        if c is None:
            continue
        if c.not_valid_after_utc < now:
            problems.append(f"{label}: {c.subject.rfc4514_string()} expired on {c.not_valid_after_utc:%Y-%m-%d}")
        elif c.not_valid_before_utc > now:
            problems.append(f"{label}: {c.subject.rfc4514_string()} is not valid before {c.not_valid_before_utc:%Y-%m-%d %H:%M} UTC")
    if cert is not None and key is not None:
        pub = getattr(key, "public_key", None)
        if pub is None or _spki(pub()) != _spki(cert.public_key()):
            problems.append(f"key_file: {key_file} is not the private key of {cert_file}")
    if cert is not None and ca is not None and not _signed_by(cert, ca):
        problems.append(f"cert_file: {cert_file} is not signed by the CA in {ca_file}")
    return problems


def issued_clients(folder: str | os.PathLike[str]) -> dict[str, str]:
    """Common name -> role of every client certificate in ``folder`` signed by its CA."""
    folder = Path(folder)
    ca = load_certificate(folder / f"{CA_NAME}.pem")
    out: dict[str, str] = {}
    for pem in sorted(folder.glob("*.pem")):
        if pem.stem in _RESERVED:
            continue
        try:
            info = describe(pem)
            cert = load_certificate(pem)
        except PkiError:
            continue
        if info.role in ROLES and not info.is_ca and _signed_by(cert, ca) and info.not_after > _now():
            out[info.common_name] = info.role
    return out


def secure_bus_settings(folder: str | os.PathLike[str]) -> tuple[object, object]:
    """``(TlsConfig, AccessConfig)`` for a daemon using the certificate folder ``folder``: the
    robot's certificate, mutual TLS, the shipped roles, and every client certificate issued
    there (its common name with the role in its OU) -- what ``bus.tls``/``bus.access`` would say."""
    from amrd.config.security import AccessConfig, TlsConfig

    folder = Path(folder)
    tls = TlsConfig(root_ca_file=str(folder / f"{CA_NAME}.pem"), cert_file=str(folder / f"{ROBOT_NAME}.pem"),
                    key_file=str(folder / f"{ROBOT_NAME}.key"), mtls=True)
    return tls, AccessConfig(enabled=True, clients=issued_clients(folder))
