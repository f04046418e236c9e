"""Zenoh sessions for the link: configuration, liveliness, publishers with fault injection.

Defaults: peer mode on loopback, multicast scouting off; the twin listens and the car connects
(``tcp/127.0.0.1:7447``). ``--connect``/``--listen`` take any Zenoh endpoints (e.g.
``tcp/192.168.1.20:7447`` to run the car stack on the Jetson), ``--mode client`` talks through a
``zenohd`` router, and ``--zenoh-config FILE`` loads a JSON5 file for TLS
(``transport/link/tls/...``) and access control (``access_control``), see the README.
``transport/unicast/lowlatency`` is never enabled: it drops payloads over ~50 KB (camera frames).
Shared memory is left on (Zenoh's default), which large frames use automatically.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass

import zenoh

from snowlane.hil import codec

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class LinkConfig:
    mode: str = "peer"
    """Zenoh mode: 'peer' or 'client' (via a zenohd router)."""
    listen: str = ""
    """Comma-separated endpoints to listen on (the twin's default: tcp/127.0.0.1:7447)."""
    connect: str = ""
    """Comma-separated endpoints to connect to (the car's default: tcp/127.0.0.1:7447)."""
    zenoh_config: str = ""
    """A Zenoh JSON5 config file applied first (TLS, access control, ...)."""

    def validate(self) -> None:
        if self.mode not in ("peer", "client"):
            raise ValueError(f"zenoh mode must be 'peer' or 'client', got {self.mode!r}")


def _endpoints(s: str) -> list[str]:
    out = [e.strip() for e in s.split(",") if e.strip()]
    for e in out:
        if "/" not in e:
            raise ValueError(f"zenoh endpoint {e!r} must look like tcp/HOST:PORT")
    return out


def open_session(cfg: LinkConfig, role: str) -> zenoh.Session:
    """Open a session; ``role`` 'twin' listens by default, anything else connects."""
    cfg.validate()
    conf = zenoh.Config.from_file(cfg.zenoh_config) if cfg.zenoh_config else zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    listen = _endpoints(cfg.listen) or ([DEFAULT_ENDPOINT] if role == "twin" and cfg.mode == "peer" else [])
    connect = _endpoints(cfg.connect) or ([] if role == "twin" else [DEFAULT_ENDPOINT])
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        raise ValueError(f"could not open the Zenoh session ({role}; listen {listen}, connect {connect}): {e}") \
            from None


class Peers:
    """Which nodes are alive, from their liveliness tokens (``snowlane/<car>/alive/<node>``)."""

    def __init__(self, session: zenoh.Session, key_all: str):
        self.alive: set[str] = set()
        self.seen: set[str] = set()
        self.lock = threading.Lock()
        self.sub = session.liveliness().declare_subscriber(key_all, self._on, history=True)

    def _on(self, sample) -> None:
        node = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(node)
                self.seen.add(node)
            else:
                self.alive.discard(node)

    def is_alive(self, node: str) -> bool:
        with self.lock:
            return node in self.alive

    def lost(self, node: str) -> bool:
        """Seen once and gone now."""
        with self.lock:
            return node in self.seen and node not in self.alive


def guarded_subscriber(session, key: str, drops, name: str, handler):
    """Subscribe ``handler(sample)`` to ``key``; anything it raises is counted as an ``error`` drop of
    ``name`` instead of escaping into Zenoh: network input never crashes a node."""

    def callback(sample) -> None:
        try:
            handler(sample)
        except Exception:  # noqa: BLE001
            drops.drop(name, "error")

    return session.declare_subscriber(key, callback)


class ChannelReader:
    """A subscriber whose samples Zenoh keeps in a ring channel of ``capacity`` without calling
    Python (no callback, no GIL on Zenoh's receive thread); a thread of ours blocks in :meth:`recv`
    (the wait releases the GIL). :meth:`wake` unblocks it with an empty sample that never leaves
    this process. ``decode(payload, seq, drops)`` is one of the codec's decoders."""

    def __init__(self, session, key: str, drops, name: str, decode, capacity: int):
        self.sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._wake = session.declare_publisher(key, allowed_destination=zenoh.Locality.SESSION_LOCAL)
        self.drops, self.name, self._decode_payload = drops, name, decode

    def recv(self):
        return self.sub.recv()

    def wake(self) -> None:
        self._wake.put(b"")

    def decode(self, sample):
        """``(meta, message)``, or None: dropped and counted (``attachment``, the decoder's own
        reasons, ``error`` for anything it raised); never raises on network input."""
        try:
            meta = codec.parse_attachment(sample.attachment)
            if meta is None:
                self.drops.drop(self.name, "attachment")
                return None
            msg = self._decode_payload(bytes(sample.payload), meta.seq, self.drops)
        except Exception:  # noqa: BLE001
            self.drops.drop(self.name, "error")
            return None
        return None if msg is None else (meta, msg)


def close_node(token, session) -> None:
    """Undeclare a node's liveliness token (its peers see it go at once) and close its session."""
    try:
        token.undeclare()
    except zenoh.ZError:
        pass  # already gone with a closing session
    session.close()
