"""``socnav certs make --out DIR``: a certificate authority and one certificate per identity, for
the secure profile (``deploy/secure/``: mutual TLS to the router, an ACL by certificate name).

Writes ``DIR/ca.pem`` and ``DIR/ca.key`` (the CA; its key stays in DIR to sign more later) and, for
every identity, ``DIR/<name>.pem`` and ``DIR/<name>.key`` (ECDSA P-256, PKCS#8, keys mode 0600).
The identities are the router and every ``cert_common_names`` of ``deploy/secure/acl.yaml``
(``--acl`` another file), plus any ``--name``; the certificate's common name is the identity, which
the router's ACL matches. The router's certificate is valid for ``localhost``, ``127.0.0.1``,
``router`` (the compose service) and every ``--host``. A CA already in DIR is reused, so
``--name intruder`` adds one more identity signed by it; an existing certificate is kept unless
``--force``. ``--renew NAME`` issues NAME a new certificate and key from the same CA (rotation:
restart that one service and it rejoins; the others keep theirs). Files are replaced atomically, so
a service starting meanwhile reads the old pair or the new one. Nothing here is committed: keep DIR out of the repository (``/certs/`` is ignored).

``socnav certs check DIR`` says what expires when: one JSON line per certificate in DIR (its file,
common name, expiry, days left, whether DIR's CA signed it), then a summary; it exits 1 when one
has expired, expires within ``--warn-days`` (default 30) or was not signed by the CA.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import re
import sys
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from services.stack.launch import ACL, acl_identities
from shared.cli import command_parser, output_dir
from shared.errors import ConfigError
from shared.keys import check_segment

ROUTER = "router"
ROUTER_HOSTS = ("localhost", "127.0.0.1", ROUTER)
MAX_DAYS = 36_500
"""The longest validity asked for (100 years; X.509 dates end at 9999)."""
_DNS_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("action", choices=("make", "check"))
    parser.add_argument("directory", nargs="?", default=None, metavar="DIR",
                        help="check: the directory of certificates to check")
    parser.add_argument("--out", default=None, metavar="DIR", help="make: where the CA and the certificates go")
    parser.add_argument("--warn-days", type=int, default=30,
                        help="check: a certificate expiring within this many days fails the check (default 30)")
    parser.add_argument("--acl", default=str(ACL), metavar="FILE",
                        help="the ACL whose cert_common_names get a certificate (default deploy/secure/acl.yaml)")
    parser.add_argument("--name", action="append", default=[], metavar="NAME",
                        help="one more identity to certify (repeatable)")
    parser.add_argument("--host", action="append", default=[], metavar="HOST",
                        help="another DNS name or IP address the router is reached at (repeatable)")
    parser.add_argument("--days", type=int, default=365, help=f"validity in days, 1-{MAX_DAYS} (default 365)")
    parser.add_argument("--force", action="store_true", help="replace existing certificates (the CA too)")
    parser.add_argument("--renew", action="append", default=[], metavar="NAME",
                        help="make: issue NAME a new certificate and key from DIR's CA (repeatable)")
    return parser


def _write(path: Path, data: bytes, private: bool) -> None:
    """Write a file atomically (a temporary file renamed over it); a private key is created mode
    0600 (never readable by others, not even briefly)."""
    temporary = path.with_name(f".{path.name}.tmp")
    if temporary.exists():
        temporary.unlink()
    fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, path)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def check_host(host: str, flag: str = "--host") -> str:
    """``host`` if it is an IP address or a DNS name (dot-separated labels of letters, digits and
    inner hyphens), else a ConfigError naming the flag: it becomes a name in the router's certificate."""
    try:
        ipaddress.ip_address(host)
        return host
    except ValueError:
        pass
    labels = host[:-1].split(".") if host.endswith(".") else host.split(".")
    if not (len(host) <= 253 and all(_DNS_LABEL.match(label) for label in labels)):
        raise ConfigError(f"{flag}: {host!r} is neither an IP address nor a DNS name")
    return host


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def make_ca(out: Path, days: int, force: bool = False) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """The CA in ``out`` (``ca.pem``, ``ca.key``): loaded when present, else made."""
    cert_path, key_path = out / "ca.pem", out / "ca.key"
    if cert_path.exists() and key_path.exists() and not force:
        try:
            cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
            key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        except ValueError as exc:
            raise ConfigError(f"--out: {cert_path} or {key_path} is not a PEM certificate/key: {exc}") from None
        return cert, key
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "socnav CA")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write(key_path, _key_pem(key), private=True)
    _write(cert_path, _cert_pem(cert), private=False)
    return cert, key


def make_identity(out: Path, name: str, ca: tuple[x509.Certificate, ec.EllipticCurvePrivateKey], days: int,
                  hosts: tuple[str, ...] = ()) -> None:
    """``out/<name>.pem`` and ``.key``: CN=name, signed by the CA, usable as TLS client and server."""
    ca_cert, ca_key = ca
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    alt_names = [_san(host) for host in dict.fromkeys((name, *hosts))]
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(alt_names), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    _write(out / f"{name}.key", _key_pem(key), private=True)
    _write(out / f"{name}.pem", _cert_pem(cert), private=False)


def make(out: Path, names: list[str], days: int = 365, hosts: tuple[str, ...] = (), force: bool = False,
         renew: tuple[str, ...] = ()) -> list[str]:
    """The CA and a certificate for the router and each name (kept when present, unless ``force``;
    those in ``renew`` issued afresh from the CA there); returns the identities written."""
    for name in renew:
        check_segment(name, "--renew")
        if not (out / "ca.pem").is_file() or not (out / "ca.key").is_file():
            raise ConfigError(f"--renew: {name}: {out} has no CA (ca.pem and ca.key) to sign with")
    if not 0 < days <= MAX_DAYS:
        raise ConfigError(f"--days: must be in 1-{MAX_DAYS}, got {days}")
    for name in names:
        check_segment(name, "--name")
    for host in hosts:
        check_host(host)
    output_dir(out, "--out")
    out.mkdir(parents=True, exist_ok=True)
    ca = make_ca(out, days, force)
    written = []
    for name in dict.fromkeys((ROUTER, *names, *renew)):
        if (out / f"{name}.pem").exists() and (out / f"{name}.key").exists() and not force and name not in renew:
            continue
        make_identity(out, name, ca, days, (*ROUTER_HOSTS, *hosts) if name == ROUTER else ())
        written.append(name)
    return written


def make_default(out: Path, acl: Path = ACL) -> list[str]:
    """The CA and the certificates of the router and every identity of ``acl`` in ``out``, where
    missing (``socnav router --make-certs``); returns the identities written."""
    return make(out, acl_identities(acl))


def check(directory: Path, warn_days: int = 30, now: datetime.datetime | None = None) -> tuple[list[dict], bool]:
    """Each certificate of ``directory`` (its ``*.pem``): name, expiry, days left, signed by the CA
    there; and whether all are fine (none expired, none within ``warn_days``, all signed by the CA)."""
    if not directory.is_dir():
        raise ConfigError(f"DIR: {directory} is not a directory")
    if warn_days < 0:
        raise ConfigError(f"--warn-days: must be >= 0, got {warn_days}")
    now = now or datetime.datetime.now(datetime.timezone.utc)
    ca_path = directory / "ca.pem"
    if not ca_path.is_file():
        raise ConfigError(f"DIR: {directory} has no ca.pem (make one with socnav certs make --out {directory})")
    ca = x509.load_pem_x509_certificate(ca_path.read_bytes())
    rows, fine = [], True
    for path in sorted(directory.glob("*.pem")):
        try:
            cert = x509.load_pem_x509_certificate(path.read_bytes())
        except ValueError as exc:
            raise ConfigError(f"DIR: {path} is not a PEM certificate: {exc}") from None
        names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        left = (cert.not_valid_after_utc - now).total_seconds() / 86_400
        try:
            cert.verify_directly_issued_by(ca)
            signed = True
        except (ValueError, TypeError, InvalidSignature):
            signed = False
        status = ("expired" if left <= 0 else "expiring" if left <= warn_days else "valid") if signed else "foreign"
        fine &= status == "valid"
        rows.append({"file": path.name, "name": names[0].value if names else "", "not_after":
                     cert.not_valid_after_utc.isoformat(), "days_left": round(left, 1), "signed_by_ca": signed,
                     "status": status})
    return rows, fine


def run(args: argparse.Namespace) -> int:
    if args.action == "check":
        if args.directory is None:
            raise ConfigError("DIR: socnav certs check needs the directory to check")
        rows, fine = check(Path(args.directory), args.warn_days)
        for row in rows:
            sys.stdout.write(json.dumps(row) + "\n")
        sys.stdout.write(json.dumps({"checked": len(rows), "fine": fine, **{
            status: sum(row["status"] == status for row in rows) for status in ("expired", "expiring", "foreign")}}) + "\n")
        return 0 if fine else 1
    if args.out is None:
        raise ConfigError("--out: socnav certs make needs the directory to write")
    identities = acl_identities(Path(args.acl))
    for name in identities:
        check_segment(name, f"--acl: {args.acl}: cert_common_names")
    names = [*identities, *args.name]
    out = Path(args.out)
    written = make(out, names, args.days, tuple(args.host), args.force, tuple(args.renew))
    sys.stdout.write(json.dumps({"certs": str(out), "written": written,
                                 "identities": list(dict.fromkeys((ROUTER, *names, *args.renew)))}) + "\n")
    return 0
