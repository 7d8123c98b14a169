"""mTLS keys of a secure run: a CA and one certificate per identity (CN = the identity).

``flexform keys init DIR`` makes them (``init``); a stack with ``security = "mtls"`` names
the folder (``keys = "DIR"``) and the supervisor checks it before starting anything
(``check``): every identity of the run has ``<name>.crt`` signed by ``ca.crt``, valid now,
its CN its name, and a private ``<name>.key`` (mode 0600). Zenoh's TLS link then does the
rest: a client without a certificate of this CA is refused at the handshake, and the router's
access control matches each link by its certificate's CN (common/acl.py).
"""

from __future__ import annotations

import datetime as dt
import os
from collections.abc import Iterable
from pathlib import Path

from common.credentials import CredentialsError, check_private
from common.topics import validate_service

CA = "ca"
VALID_DAYS = 365


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def init(folder: Path, identities: Iterable[str], days: int = VALID_DAYS) -> list[Path]:
    """A new CA and a key and certificate per identity in ``folder`` (created; existing
    certificates of these names are replaced, the CA only if there is none)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.UTC)
    pem = serialization.Encoding.PEM
    if (folder / f"{CA}.key").exists():
        ca_key = serialization.load_pem_private_key((folder / f"{CA}.key").read_bytes(), None)
        ca_cert = x509.load_pem_x509_certificate((folder / f"{CA}.crt").read_bytes())
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "flexform-ca")])
        ca_cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
                   .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
                   .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                   .sign(ca_key, hashes.SHA256()))
        _write_private(folder / f"{CA}.key", ca_key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                                                   serialization.NoEncryption()))
        (folder / f"{CA}.crt").write_bytes(ca_cert.public_bytes(pem))
    made = []
    for who in dict.fromkeys(validate_service(i) for i in identities):
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, who)]))
                .issuer_name(ca_cert.subject).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
                # the router's certificate is also a server's: a name the clients may dial
                .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.DNSName(who)]),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_private(folder / f"{who}.key", key.private_bytes(pem, serialization.PrivateFormat.PKCS8,
                                                                 serialization.NoEncryption()))
        (folder / f"{who}.crt").write_bytes(cert.public_bytes(pem))
        made.append(folder / f"{who}.crt")
    return made


def check(folder: Path, identities: Iterable[str]) -> None:
    """CredentialsError naming the file for the first identity whose certificate is missing,
    not of this CA, expired or not yet valid, of another CN, or whose key others may read."""
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

    folder = Path(folder)
    ca_path = folder / f"{CA}.crt"
    try:
        ca = x509.load_pem_x509_certificate(ca_path.read_bytes())
    except (OSError, ValueError) as e:
        raise CredentialsError(f"{ca_path}: no usable CA certificate ({e}); make one with "
                               f"`flexform keys init {folder}`") from None
    now = dt.datetime.now(dt.UTC)
    for who in identities:
        path = folder / f"{who}.crt"
        try:
            cert = x509.load_pem_x509_certificate(path.read_bytes())
        except (OSError, ValueError) as e:
            raise CredentialsError(f"{path}: no usable certificate for {who!r} ({e})") from None
        try:
            ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
        except Exception:  # InvalidSignature, or a CA key of another kind
            raise CredentialsError(f"{path}: not signed by {ca_path}") from None
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            raise CredentialsError(f"{path}: valid {cert.not_valid_before_utc:%Y-%m-%d} to "
                                   f"{cert.not_valid_after_utc:%Y-%m-%d}, not now")
        cns = [a.value for a in cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)]
        if cns != [who]:
            raise CredentialsError(f"{path}: common name {cns}, expected [{who!r}]")
        check_private(folder / f"{who}.key")


def _files(folder: Path | str, who: str) -> tuple[str, str, str]:
    folder = Path(folder).resolve()
    return str(folder / f"{CA}.crt"), str(folder / f"{who}.key"), str(folder / f"{who}.crt")


def client_tls(folder: Path | str, who: str) -> dict:
    """Zenoh's transport/link/tls of a client presenting ``who``'s certificate. enable_mtls on
    this side too: without it no certificate is sent and nothing is delivered (measured). The
    router is trusted for its CA's signature, not its host name (one run's router moves)."""
    ca, key, cert = _files(folder, who)
    return {"root_ca_certificate": ca, "connect_private_key": key, "connect_certificate": cert,
            "enable_mtls": True, "verify_name_on_connect": False}


def router_tls(folder: Path | str, who: str = "router") -> dict:
    """The router's transport/link/tls: its own certificate, and every client must show one."""
    ca, key, cert = _files(folder, who)
    return {"root_ca_certificate": ca, "listen_private_key": key, "listen_certificate": cert, "enable_mtls": True}
