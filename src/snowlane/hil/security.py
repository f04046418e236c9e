"""TLS certificates and Zenoh access control for a HIL link between two hosts.

``snowlane hil secure --out DIR`` writes a private certificate authority, one certificate per node
(``twin``, ``car``; the certificate's common name is the node's name) and two Zenoh configs:

* ``twin.json5`` listens on ``tls/HOST:PORT`` with mutual TLS (every peer must show a certificate
  of this authority) and carries the **access-control rules**: only the peer whose certificate says
  ``car`` may put ``cmd``, ``policy/inputs``, ``status/car`` and the debug images; only the twin
  itself publishes the camera, the T265, the map and the clock (it is the one process that may
  put them into the link). Everything else is denied.
* ``car.json5`` connects to it with the car's certificate, listens on nothing (no other peer can reach
  the car directly) and accepts from the link only what the twin (common name ``twin``) puts.

``hil twin|car|session --zenoh-config FILE`` loads them (``snowlane.hil.link``). The access control
lives in the listening twin's Zenoh runtime: a peer with another certificate may connect, but what
it puts on the car's keys is never delivered (tested). Zenoh's ACL reference:
https://zenoh.io/docs/manual/access-control, TLS: https://zenoh.io/docs/manual/tls.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
from pathlib import Path

from snowlane.hil.keys import Keys

CAR_PUTS = ("cmd", "policy/inputs", "status/car", "debug/desnowed", "debug/attention", "alive/car/*")
TWIN_PUTS = ("camera/image", "t265/odom", "t265/imu", "map", "clock", "status/twin", "alive/twin/*")


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(key, path: Path) -> None:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    path.chmod(0o600)


def make_certificates(out: str | Path, names=("twin", "car"), hosts=("localhost", "127.0.0.1"),
                      days: int = 365) -> dict[str, dict[str, str]]:
    """A certificate authority (``ca.pem``) and for each name a key and a certificate signed by it, with
    ``hosts`` (DNS names or IP addresses) as subject alternative names. Returns the paths by name."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(_name("snowlane-ca")).issuer_name(_name("snowlane-ca"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                       key_encipherment=False, data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    _write_key(ca_key, out / "ca.key")
    sans = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    paths = {"ca": {"cert": str(out / "ca.pem")}}
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH,
                                                      x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(key, out / f"{name}.key")
        paths[name] = {"cert": str(out / f"{name}.pem"), "key": str(out / f"{name}.key")}
    return paths


def access_control(role: str, car_id: str = "jetracer") -> dict:
    """The ``access_control`` block of ``role``'s Zenoh config. The twin accepts from a remote peer only the
    car's puts (certificate common name ``car``); the car accepts only the twin's (common name ``twin``). A
    peer with any other certificate matches no subject: everything it sends or asks for is denied."""
    if role not in ("twin", "car"):
        raise ValueError(f"role must be 'twin' or 'car', got {role!r}")
    k = Keys(car_id)
    key = lambda suffix: f"snowlane/{k.car_id}/{suffix}"  # noqa: E731
    peer, puts = ("car", CAR_PUTS) if role == "twin" else ("twin", TWIN_PUTS)
    hears = ["put", "declare_subscriber", "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "peer-puts", "permission": "allow", "flows": ["ingress"], "messages": ["put", "liveliness_token"],
             "key_exprs": [key(s) for s in puts]},
            {"id": "peer-hears", "permission": "allow", "flows": ["egress"], "messages": hears, "key_exprs": [key("**")]},
            {"id": "peer-subscribes", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
             "key_exprs": [key("**")]},
        ],
        "subjects": [{"id": peer, "cert_common_names": [peer]}],
        "policies": [{"rules": ["peer-puts", "peer-hears", "peer-subscribes"], "subjects": [peer]}],
    }


def tls_config(certs: dict, role: str, endpoint: str, car_id: str = "jetracer") -> dict:
    """The Zenoh config of ``role`` ('twin' listens on ``endpoint`` with mutual TLS and the access control;
    'car' connects to it)."""
    tls = {"root_ca_certificate": certs["ca"]["cert"], "enable_mtls": True, "verify_name_on_connect": True}
    if role == "twin":
        tls |= {"listen_certificate": certs["twin"]["cert"], "listen_private_key": certs["twin"]["key"]}
        conf = {"listen": {"endpoints": [endpoint]}}
    else:  # the car listens on nothing, so no peer can reach it but through the twin's link
        tls |= {"connect_certificate": certs[role]["cert"], "connect_private_key": certs[role]["key"]}
        conf = {"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}}
    acl = access_control(role if role in ("twin", "car") else "car", car_id)
    return {"mode": "peer", "transport": {"link": {"tls": tls}}, "scouting": {"multicast": {"enabled": False},
            "gossip": {"enabled": False}}, "access_control": acl, **conf}


def write_secure_setup(out: str | Path, host: str = "127.0.0.1", port: int = 7447, car_id: str = "jetracer",
                       extra_hosts: tuple[str, ...] = ()) -> dict:
    """Certificates plus ``twin.json5`` and ``car.json5`` for a twin on ``host:port`` (``snowlane hil secure``)."""
    if not 0 < port < 65536:
        raise ValueError(f"port must be in 1..65535, got {port}")
    out = Path(out)
    hosts = tuple(dict.fromkeys((host, "localhost", "127.0.0.1", *extra_hosts)))
    certs = make_certificates(out, ("twin", "car"), hosts)
    endpoint = f"tls/{host}:{port}"
    files = {}
    for role in ("twin", "car"):
        path = out / f"{role}.json5"
        path.write_text(json.dumps(tls_config(certs, role, endpoint, car_id), indent=2))
        files[role] = str(path)
    return {"endpoint": endpoint, "configs": files, "certificates": certs}
