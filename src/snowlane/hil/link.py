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
import secrets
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
    try:
        conf = zenoh.Config.from_file(cfg.zenoh_config) if cfg.zenoh_config else zenoh.Config()
    except (zenoh.ZError, OSError, ValueError) as e:
        raise ValueError(f"zenoh config {cfg.zenoh_config}: {e}") from None
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    in_file = lambda key: isinstance(json.loads(conf.get_json(key)), list)  # noqa: E731  (the file set it)
    listen = _endpoints(cfg.listen) or ([DEFAULT_ENDPOINT] if role == "twin" and cfg.mode == "peer"
                                        and not in_file("listen/endpoints") else [])
    connect = _endpoints(cfg.connect) or ([] if role == "twin" or in_file("connect/endpoints") else [DEFAULT_ENDPOINT])
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        why = str(e).split(" at /", 1)[0].strip()[:300]  # Zenoh appends the Rust source location
        raise ValueError(f"could not open the Zenoh session ({role}; listen {listen}, connect {connect}): {why}") \
            from None


def new_sender() -> int:
    """A node run's sender number (random, never 0: 0 is what a message without one says)."""
    return secrets.randbits(63) | 1


def declare_node(session: zenoh.Session, keys, node: str, sender: int):
    """The liveliness token of this node run (``alive/<node>/<sender>``)."""
    return session.liveliness().declare_token(keys.alive(node, sender))


class Peers:
    """Which nodes are alive and the sender numbers of their runs, from their liveliness tokens
    (``snowlane/<car>/alive/<node>/<sender>``). A message is from a peer when its attachment's sender
    is one of that node's live tokens: :meth:`sends` is the filter the subscribers apply."""

    def __init__(self, session: zenoh.Session, key_all: str):
        self.alive: dict[str, set[int]] = {}
        self.seen: set[str] = set()
        self.lock = threading.Lock()
        self.sub = session.liveliness().declare_subscriber(key_all, self._on, history=True)

    def _on(self, sample) -> None:
        parts = str(sample.key_expr).split("/alive/", 1)[-1].split("/")
        try:
            node, sender = parts[0], int(parts[1], 16) if len(parts) == 2 else None
        except ValueError:
            return  # a token that is not a node run's
        if sender is None:
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.setdefault(node, set()).add(sender)
                self.seen.add(node)
            else:
                self.alive.get(node, set()).discard(sender)

    def is_alive(self, node: str) -> bool:
        with self.lock:
            return bool(self.alive.get(node))

    def sends(self, node: str):
        """``accept(sender) -> bool``: whether a message's sender is a live run of ``node``."""

        def accept(sender: int) -> bool:
            with self.lock:
                return sender in self.alive.get(node, ())

        return accept

    def lost(self, node: str) -> bool:
        """Seen once and gone now."""
        with self.lock:
            return node in self.seen and not self.alive.get(node)


def guarded_subscriber(session, key: str, drops, name: str, handler, accept=None):
    """Subscribe ``handler(sample, meta)`` to ``key``: a sample without a valid attachment, or (with
    ``accept(sender) -> bool``) from a sender that is not the peer, is dropped and counted; anything the
    handler raises is counted as an ``error`` drop of ``name`` instead of escaping into Zenoh: network
    input never crashes a node."""

    def callback(sample) -> None:
        try:
            meta = codec.parse_attachment(sample.attachment)
            if meta is None:
                drops.drop(name, "attachment")
            elif accept is not None and not accept(meta.sender):
                drops.drop(name, "sender")
            else:
                handler(sample, meta)
        except Exception:  # noqa: BLE001
            drops.drop(name, "error")

    return session.declare_subscriber(key, callback)


class SampleCheck:
    """``check(sample) -> (meta, message) | None``: a sample without a valid attachment, from a sender that
    ``accept(sender)`` refuses (``sender``), that ``decode(payload, seq, drops)`` (one of the codec's decoders)
    refuses, or (with a :class:`~snowlane.hil.codec.SequenceGuard`) out of order per sender (``stale``,
    ``jump``) is dropped and counted under ``name``; so (with a :class:`~snowlane.hil.codec.StampGate`) is one
    whose header stamp jumps out of the sender's stream (``stamp``), before the sequence guard sees it (so a
    lock-step resend of the same message, intact, is not ``stale``); anything else raised is an ``error`` drop.
    Never raises on network input."""

    def __init__(self, drops, name: str, decode, accept=None, guard: codec.SequenceGuard | None = None,
                 stamps: codec.StampGate | None = None):
        self.drops, self.name, self._decode_payload = drops, name, decode
        self.accept, self.guard, self.stamps = accept, guard, stamps

    def __call__(self, sample):
        try:
            meta = codec.parse_attachment(sample.attachment)
            if meta is None:
                self.drops.drop(self.name, "attachment")
                return None
            if self.accept is not None and not self.accept(meta.sender):
                self.drops.drop(self.name, "sender")
                return None
            msg = self._decode_payload(bytes(sample.payload), meta.seq, self.drops)
            if msg is not None and self.stamps is not None:
                refused = self.stamps.check(meta.sender, msg.stamp_s)
                if refused:
                    self.drops.drop(self.name, refused)
                    return None
            if msg is not None and self.guard is not None:
                refused = self.guard.check(meta.sender, meta.seq)
                if refused:
                    self.drops.drop(self.name, refused)
                    return None
        except Exception:  # noqa: BLE001
            self.drops.drop(self.name, "error")
            return None
        return None if msg is None else (meta, msg)


class ChannelReader:
    """A subscriber whose samples Zenoh keeps in a ring channel of ``capacity`` without calling
    Python (no callback, no GIL on Zenoh's receive thread); a thread of ours blocks in :meth:`recv`
    (the wait releases the GIL) and checks each sample with :meth:`decode` (a :class:`SampleCheck`).
    :meth:`wake` unblocks it with an empty sample that never leaves this process. For high-rate
    streams whose every sample counts (T265 odometry, 200 Hz); a flood can push samples out of the ring."""

    def __init__(self, session, key: str, drops, name: str, decode, capacity: int, accept=None,
                 guard: codec.SequenceGuard | None = None, stamps: codec.StampGate | None = None):
        self.sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._wake = session.declare_publisher(key, allowed_destination=zenoh.Locality.SESSION_LOCAL)
        self.decode = SampleCheck(drops, name, decode, accept, guard, stamps)
        self.drops = drops

    def recv(self):
        return self.sub.recv()

    def wake(self) -> None:
        self._wake.put(b"")


class NewestReader:
    """The newest valid sample of a key, for streams where only the newest counts (camera frames): each
    sample is checked on arrival, on Zenoh's thread (a :class:`SampleCheck`: an image's checks take ~15 us),
    and only one that passes replaces the one waiting. So a flood of forged or out-of-order samples never
    pushes a real one out, as it could from a ring channel. :meth:`recv` blocks until a new one (or
    :meth:`wake`: None)."""

    def __init__(self, session, key: str, drops, name: str, decode, accept=None,
                 guard: codec.SequenceGuard | None = None, stamps: codec.StampGate | None = None):
        self.check = SampleCheck(drops, name, decode, accept, guard, stamps)
        self.cond = threading.Condition()
        self._newest, self._woken = None, False
        self.sub = session.declare_subscriber(key, self._arrive)

    def _arrive(self, sample) -> None:
        got = self.check(sample)
        if got is not None:
            with self.cond:
                self._newest = got
                self.cond.notify_all()

    def recv(self, timeout: float | None = None):
        """``(meta, message)`` of the newest valid sample not yet taken; None on :meth:`wake` or timeout."""
        with self.cond:
            self.cond.wait_for(lambda: self._newest is not None or self._woken, timeout)
            got, self._newest, self._woken = self._newest, None, False
            return got

    def wake(self) -> None:
        with self.cond:
            self._woken = True
            self.cond.notify_all()


def close_node(token, session) -> None:
    """Undeclare a node's liveliness token (its peers see it go at once) and close its session."""
    try:
        token.undeclare()
    except zenoh.ZError:
        pass  # already gone with a closing session
    session.close()
