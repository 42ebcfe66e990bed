"""A run's keys: a certificate authority (CA) and one certificate per host (CN = the host's
name), made with `cryptography` (the `secure` extra), written owner-only. Zenoh's TLS
verifies them; agentd only makes them and checks, before a launch, that a host's files are
there, private, its own and signed by the CA (README, "Security").

Layout of a keys directory: ca.pem, ca.key (only on the machine that issues), and
<host>.pem, <host>.key for each host.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import stat
from dataclasses import dataclass
from pathlib import Path

CA_CERT, CA_KEY = "ca.pem", "ca.key"
DEFAULT_DAYS = 365


class KeysError(ValueError):
    pass


@dataclass(frozen=True)
class TlsFiles:
    """What a hub's TLS configuration needs: the run CA and this host's certificate/key."""

    ca: str
    certificate: str
    key: str


def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
    except ImportError:
        raise KeysError("keys need the `cryptography` package: pip install -e \".[secure]\"")\
            from None
    return x509, hashes, serialization, ec


def _write_private(path: Path, data: bytes, force: bool) -> None:
    """Write owner-only (0600), atomically; refuse to replace unless `force`."""
    if path.exists() and not force:
        raise KeysError(f"{path}: exists (use --force to replace it)")
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _private_dir(directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(directory, 0o700)


def _name(x509, common_name: str):
    from cryptography.x509.oid import NameOID
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def init(directory: str, *, days: int = 3650, force: bool = False) -> list[str]:
    """Make a run CA in `directory` (created owner-only); returns the files written."""
    x509, hashes, serialization, ec = _crypto()
    d = Path(directory)
    _private_dir(d)
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    name = _name(x509, "agentd run CA")
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    _write_private(d / CA_KEY, _key_pem(serialization, key), force)
    _write_private(d / CA_CERT, cert.public_bytes(serialization.Encoding.PEM), True)
    return [str(d / CA_KEY), str(d / CA_CERT)]


def issue(directory: str, host: str, *, addresses: tuple[str, ...] = (),
          days: int = DEFAULT_DAYS, force: bool = False) -> list[str]:
    """Issue <host>.pem/<host>.key signed by the CA in `directory`. The CN is the host's
    name (what the access control matches); `addresses` are added as IP subject names."""
    x509, hashes, serialization, ec = _crypto()
    from cryptography.x509.oid import ExtendedKeyUsageOID
    d = Path(directory)
    try:
        ca_key = serialization.load_pem_private_key((d / CA_KEY).read_bytes(), None)
        ca_cert = x509.load_pem_x509_certificate((d / CA_CERT).read_bytes())
    except FileNotFoundError as exc:
        raise KeysError(f"{exc.filename}: no CA here (run `agentd keys init {directory}`)")\
            from None
    except ValueError as exc:
        raise KeysError(f"{d}: not a usable CA: {exc}") from None
    names: list = [x509.DNSName(host)]
    for a in addresses:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(a)))
        except ValueError:
            raise KeysError(f"--address: {a!r}: not an IP address") from None
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(_name(x509, host))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write_private(d / f"{host}.key", _key_pem(serialization, key), force)
    _write_private(d / f"{host}.pem", cert.public_bytes(serialization.Encoding.PEM), True)
    return [str(d / f"{host}.key"), str(d / f"{host}.pem")]


def _key_pem(serialization, key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def for_host(directory: str, host: str) -> TlsFiles:
    """This host's TLS files, checked: present, the key readable by its owner only, the
    certificate's CN is `host`, signed by the directory's CA and valid now."""
    d = Path(directory)
    files = TlsFiles(str(d / CA_CERT), str(d / f"{host}.pem"), str(d / f"{host}.key"))
    for path in (files.ca, files.certificate, files.key):
        if not os.path.isfile(path):
            raise KeysError(f"{path}: --keys: not found (agentd keys issue {directory} "
                            f"--host {host})")
    mode = stat.S_IMODE(os.stat(files.key).st_mode)
    if mode & 0o077:
        raise KeysError(f"{files.key}: --keys: readable by others (mode {mode:04o}); "
                        f"chmod 600 it")
    x509, _, _, _ = _crypto()
    try:
        ca = x509.load_pem_x509_certificate(Path(files.ca).read_bytes())
        cert = x509.load_pem_x509_certificate(Path(files.certificate).read_bytes())
    except ValueError as exc:
        raise KeysError(f"{directory}: --keys: not a PEM certificate: {exc}") from None
    from cryptography.x509.oid import NameOID
    cns = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if cns != [host]:
        raise KeysError(f"{files.certificate}: --keys: certificate is for {cns}, not for "
                        f"host {host!r}")
    try:
        cert.verify_directly_issued_by(ca)
    except Exception:
        raise KeysError(f"{files.certificate}: --keys: not signed by {files.ca}") from None
    now = datetime.datetime.now(datetime.UTC)
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise KeysError(f"{files.certificate}: --keys: not valid now (valid "
                        f"{cert.not_valid_before_utc:%Y-%m-%d} to "
                        f"{cert.not_valid_after_utc:%Y-%m-%d})")
    return files
