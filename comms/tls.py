"""TLS for a run across hosts: a private certificate authority, the router's certificate, and the
Zenoh settings that use them.

``bwexplore certs --out DIR --host world.lan --host 10.0.0.5`` writes, into DIR: ``ca.pem`` (the
authority's certificate: give it to every robot), ``ca.key`` (its key: keep it off the robots),
``router.pem`` and ``router.key`` (the world's certificate for those names and addresses, and its
key; mode 0600). ``bwexplore world --tls DIR`` listens on a ``tls/HOST:PORT`` endpoint with them;
``bwexplore robot --tls DIR`` (only ``ca.pem`` needs to be there) connects to it and refuses a
router whose certificate the authority did not sign for the name it dials. Authentication stays
Zenoh's user/password (``comms.security``), now inside the encrypted link; key expressions,
scans and messages no longer cross the network in the clear.

Certificates are made with the ``cryptography`` package (a well-kept library: X.509 is not code to
write by hand); EC P-256 keys, SHA-256 signatures.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
from dataclasses import dataclass
from pathlib import Path


class TlsError(ValueError):
    """TLS files or endpoints that cannot be used; the message says which and why."""


def _named(name: str) -> property:
    """A file of the folder by its fixed name (one place for each name)."""
    return property(lambda self: self.folder / name, doc=name)


@dataclass(frozen=True)
class TlsFiles:
    folder: Path
    ca = _named("ca.pem")
    ca_key = _named("ca.key")
    cert = _named("router.pem")
    key = _named("router.key")

    def robot_cert(self, i: int) -> Path:
        return self.folder / f"robot{i}.pem"

    def robot_key(self, i: int) -> Path:
        return self.folder / f"robot{i}.key"

    def check(self, router: bool, robot: int | None = None) -> "TlsFiles":
        need = [self.ca] + ([self.cert, self.key] if router else [])
        if robot is not None:
            need += [self.robot_cert(robot), self.robot_key(robot)]
        missing = [p.name for p in need if not p.is_file()]
        if missing:
            raise TlsError(f"--tls {self.folder}: no {', '.join(missing)} there (make them with `bwexplore certs "
                           f"--out {self.folder} --host HOST`)")
        return self


def make_certs(folder: Path, hosts: list[str], robots: int = 0, days: int = 365) -> TlsFiles:
    """A fresh authority, a router certificate for ``hosts`` (DNS names or IP addresses) and a client
    certificate for each of ``robots`` robots (mutual TLS: the world refuses a robot without one)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if not hosts:
        raise TlsError("give the world's host name(s) or address(es) with --host (robots check the name they dial)")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    now = dt.datetime.now(dt.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "bwexplore run CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
          .not_valid_after(now + dt.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                       key_encipherment=False, data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    names: list = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, hosts[0])]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    files = TlsFiles(folder)
    robot_pairs = []
    for i in range(robots):
        rkey = ec.generate_private_key(ec.SECP256R1())
        rcert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"robot{i}")]))
                 .issuer_name(ca_name).public_key(rkey.public_key()).serial_number(x509.random_serial_number())
                 .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
                 .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                 .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                 .sign(ca_key, hashes.SHA256()))
        robot_pairs.append((i, rcert, rkey))

    def write(path: Path, data: bytes, secret: bool) -> None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if secret else 0o644)
        with os.fdopen(fd, "wb") as f:
            f.write(data)

    pem = serialization.Encoding.PEM
    plain = serialization.NoEncryption()
    write(files.ca, ca.public_bytes(pem), False)
    write(files.ca_key, ca_key.private_bytes(pem, serialization.PrivateFormat.PKCS8, plain), True)
    write(files.cert, cert.public_bytes(pem), False)
    write(files.key, key.private_bytes(pem, serialization.PrivateFormat.PKCS8, plain), True)
    for i, rcert, rkey in robot_pairs:
        write(files.robot_cert(i), rcert.public_bytes(pem), False)
        write(files.robot_key(i), rkey.private_bytes(pem, serialization.PrivateFormat.PKCS8, plain), True)
    return files


def check_endpoints(endpoints: list[str], flag: str, tls: bool) -> None:
    """With TLS every endpoint is ``tls/...``; without it none is (a tls/ endpoint needs --tls)."""
    schemes = {e.split("/", 1)[0] for e in endpoints}
    if tls and schemes != {"tls"}:
        raise TlsError(f"{flag} {','.join(endpoints)}: with --tls give tls/HOST:PORT endpoints")
    if not tls and "tls" in schemes:
        raise TlsError(f"{flag} {','.join(endpoints)}: a tls/ endpoint needs --tls DIR (the run's certificates)")


def apply_tls(conf, files: TlsFiles, router: bool, robot: int | None = None, mutual: bool = True):
    """Zenoh TLS settings on ``conf``: the authority for every link; the router's certificate to
    listen (with ``mutual``, it asks every robot for a certificate the authority signed); robot
    ``robot``'s own certificate to connect with."""
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(files.ca)))
    if router:
        conf.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(files.cert)))
        conf.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(files.key)))
    if mutual:
        conf.insert_json5("transport/link/tls/enable_mtls", "true")
    if robot is not None:
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(files.robot_cert(robot))))
        conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(files.robot_key(robot))))
    return conf
