"""``darc certs``: a test certificate authority and one certificate per DARC identity, for the
secure profile (``deploy/secure/``): TLS with mutual authentication, and Zenoh access control
keyed on the certificates' common names.

Identities (common names): one per service (simulator, predictor, sampler, planner, bridge, viz),
worker, and client (a generic tool: may read and query, may not serve, publish or declare a
service's liveliness token; ``deploy/secure/acl.json5``). The viz has its own identity although it
only reads: it serves its own health and declares ``alive/viz``, which ``client`` may not. Files:
``ca.pem`` (+ ``ca.key``), and ``<name>.pem`` / ``<name>.key`` for each identity, all under ``--out``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

IDENTITIES = ("simulator", "predictor", "sampler", "planner", "bridge", "viz", "worker", "client")


def _key():
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key) -> None:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    path.chmod(0o600)


def make_ca(out: Path, days: int = 365):
    key = _key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "DARC test CA")])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(True, False, False, False, False, True, True, False, False), critical=True)
            .sign(key, hashes.SHA256()))
    (out / "ca.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(out / "ca.key", key)
    return cert, key


def make_leaf(out: Path, name: str, ca_cert, ca_key, days: int = 365) -> None:
    key = _key()
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.DNSName(name),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(ca_key, hashes.SHA256()))
    (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(out / f"{name}.key", key)


def generate(out: str | Path, names=IDENTITIES, days: int = 365) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ca_cert, ca_key = make_ca(out, days)
    for n in names:
        make_leaf(out, n, ca_cert, ca_key, days)
    return out


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="deploy/secure/certs", help="output folder (default deploy/secure/certs)")
    p.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    p.add_argument("names", nargs="*", default=list(IDENTITIES),
                   help=f"identities (common names); default all: {', '.join(IDENTITIES)}")


def run(a: argparse.Namespace) -> int:
    out = generate(a.out, a.names, a.days)
    print(f"wrote a test CA and {len(a.names)} certificates ({', '.join(a.names)}) to {out}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="darc certs", description=__doc__.splitlines()[0])
    add_args(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
