"""The bus across machines: mutual TLS identities, and the router's access control by identity.

Every process presents a certificate whose Common Name is its identity; the router admits only
certificates of the deployment's CA and lets each identity do only its part of the contract: the
controller alone commands the arm, the arm (emulator or bridge) alone publishes its state, the
recorder and monitors only listen. Sessions are Zenoh clients of the router, so every sample passes
the router's checks (peers would exchange data over direct links, around them).
"""

from __future__ import annotations

import datetime
import ipaddress
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from hil.errors import ConfigError
from hil.keys import Keys, Role

__all__ = [
    "ARM_IDENTITIES",
    "IDENTITIES",
    "Rights",
    "TlsFiles",
    "access_control",
    "default_identity",
    "tls_files",
    "write_certificates",
]

IDENTITIES: Final = ("router", "controller", "emulator", "bridge", "trajectory", "recorder", "monitor")
"""The certificates a deployment holds; `monitor` is `hil up`'s own session and other read-only tools."""
ARM_IDENTITIES: Final = ("emulator", "bridge")
"""Identities that may be the arm: the emulator, or a bridge to the real robot and sensor."""
CA: Final = "ca"
_IDENTITY_OF_COMMAND: Final = {"replay": "trajectory", "up": "monitor", "analyze": "monitor"}


def default_identity(command: str) -> str:
    """The identity a `hil` command presents unless told otherwise: its own name, or the role it plays."""
    return _IDENTITY_OF_COMMAND.get(command, command)


@dataclass(frozen=True)
class TlsFiles:
    ca: Path
    certificate: Path
    key: Path


def tls_files(directory: str | Path, identity: str) -> TlsFiles:
    """The CA certificate and the identity's certificate and key in `directory`; ConfigError if one is missing."""
    d = Path(directory)
    files = TlsFiles(d / f"{CA}.pem", d / f"{identity}.pem", d / f"{identity}.key")
    for path in (files.ca, files.certificate, files.key):
        if not path.is_file():
            hint = "" if d.is_dir() else f" ({d} is not a directory)"
            raise ConfigError("tls", f"no {path.name} for identity {identity!r} in {d}{hint}; see `hil certs`")
    return files


def write_certificates(
    directory: str | Path,
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    identities: Iterable[str] = IDENTITIES,
    days: int = 825,
    force: bool = False,
) -> list[Path]:
    """A CA, and a certificate and key for each identity signed by it (the router's valid for `hosts`,
    the names and addresses it is reached at). Refuses to overwrite a CA unless `force`."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    d = Path(directory)
    if (d / f"{CA}.pem").exists() and not force:
        raise ConfigError("out", f"{d / (CA + '.pem')} exists; pass --force to issue a new CA and certificates")
    d.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    written: list[Path] = []

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def save(stem: str, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
        key_path, cert_path = d / f"{stem}.key", d / f"{stem}.pem"
        key_path.write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            )
        )
        key_path.chmod(0o600)
        cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        written.extend((cert_path, key_path))

    def usage(ca: bool) -> x509.KeyUsage:
        return x509.KeyUsage(
            digital_signature=not ca, content_commitment=False, key_encipherment=False, data_encipherment=False,
            key_agreement=False, key_cert_sign=ca, crl_sign=ca, encipher_only=False, decipher_only=False,
        )  # fmt: skip

    both_ways = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(name("baornn-hil CA"))
        .issuer_name(name("baornn-hil CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(usage(ca=True), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    save(CA, ca_key, ca_cert)
    for identity in identities:
        key = ec.generate_private_key(ec.SECP256R1())
        # rustls checks the name a client dials against the certificate's subject alternative names
        alt: list[x509.GeneralName] = [x509.DNSName(identity)]
        if identity == "router":
            for host in hosts:
                try:
                    alt.append(x509.IPAddress(ipaddress.ip_address(host)))
                except ValueError:
                    alt.append(x509.DNSName(host))
        cert = (
            x509.CertificateBuilder()
            .subject_name(name(identity))
            .issuer_name(ca_cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(usage(ca=False), critical=True)
            .add_extension(both_ways, critical=False)
            .add_extension(x509.SubjectAlternativeName(alt), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        save(identity, key, cert)
    return written


# Access control. Zenoh checks each message as it enters the router (ingress, from its sender) and as it
# leaves (egress, to each receiver), so each right is a pair of rules: to publish on a key, its puts in
# and the declarations of subscribers out (or a Publisher never learns that anyone listens); to
# subscribe, its declaration in and the puts out.


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


@dataclass(frozen=True)
class Rights:
    """What one group of identities may do, by key expression."""

    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    """Queryables it declares and answers."""
    query: tuple[str, ...] = ()

    def rules(self, group: str, everything: Sequence[str]) -> list[dict[str, Any]]:
        """The group's rules; `everything` covers the arm's keys."""
        rules = []
        if self.publish:  # a wildcard subscription (the recorder's) too must reach a Publisher, or it never sends
            rules.append(_rule(f"{group}-routes-out", "egress", ["declare_subscriber"], list(everything)))
        pairs: tuple[tuple[str, tuple[str, ...], list[str], list[str]], ...] = (
            ("put", self.publish, ["put"], []),
            ("sub", self.subscribe, ["declare_subscriber"], ["put"]),
            ("serve", self.serve, ["declare_queryable", "reply"], ["query"]),
            ("query", self.query, ["query"], ["declare_queryable", "reply"]),
        )
        for name, keys, ingress, egress in pairs:
            if keys:
                rules.append(_rule(f"{group}-{name}-in", "ingress", ingress, list(keys)))
                if egress:
                    rules.append(_rule(f"{group}-{name}-out", "egress", egress, list(keys)))
        return rules


LIVELINESS: Final = ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query", "reply"]
"""Every identity may declare and see the services' liveliness tokens (`hil up` waits on them)."""


def access_control(keys: Keys) -> dict[str, Any]:
    """The router's `access_control` section for one arm's keys: deny by default, each identity its part."""
    k = keys
    state = tuple(k.of(r) for r in (Role.JOINTS, Role.EE_POSE, Role.TRUTH, Role.TF, Role.DESCRIPTION))
    groups = {  # group: (its identities, its rights)
        "controller": (
            ["controller"],
            Rights(
                publish=(k.command, k.status, k.faults, k.diagnostics),
                subscribe=(k.reference_pose, k.joints, k.ee_pose),
                query=(k.robot_description,),
            ),
        ),
        "arm": (
            list(ARM_IDENTITIES),
            Rights(publish=(*state, k.faults, k.diagnostics), subscribe=(k.command,), serve=(k.robot_description,)),
        ),
        "trajectory": (["trajectory"], Rights(publish=(k.reference_pose, k.faults, k.diagnostics))),
        "listener": (
            ["recorder", "monitor"],
            Rights(subscribe=tuple(k.subscriptions), query=(k.robot_description,)),
        ),
    }
    alive = [f"{k.ns}/alive/**"]
    liveliness = [_rule(f"liveliness-{flow}", flow, LIVELINESS, alive) for flow in ("ingress", "egress")]
    rules, policies = list(liveliness), []
    for group, (_, rights) in groups.items():
        own = rights.rules(group, k.subscriptions)
        rules += own
        ids = [r["id"] for r in own] + [r["id"] for r in liveliness]
        policies.append({"id": group, "rules": ids, "subjects": [group]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": group, "cert_common_names": names} for group, (names, _) in groups.items()],
        "policies": policies,
    }
