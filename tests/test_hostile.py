"""Hostile input on the link: forged sequence numbers, bad status documents, oversized maps, outsiders."""

import json
import math

import numpy as np
import pytest

from snowlane.hil import codec
from snowlane.hil.clock import CommandInbox
from snowlane.logs import messages as m


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_one_forged_number_far_ahead_never_makes_the_real_stream_stale():
    g = codec.SequenceGuard(max_jump=90)
    assert [g.check(7, s) for s in (1, 2, 3)] == [None] * 3
    assert g.check(7, 2**40) == "jump"
    assert [g.check(7, s) for s in (4, 5, 6)] == [None] * 3  # the real frames go on
    assert g.check(7, 6) == "stale" and g.check(7, 5) == "stale"
    assert g.check(9, 2**40) is None  # another sender has its own numbering


def test_a_burst_of_forged_numbers_is_not_adopted_while_the_real_stream_flows():
    clock = FakeClock()
    g = codec.SequenceGuard(max_jump=90, clock=clock)
    g.check(1, 10)
    real = 10
    for i in range(200):  # a forger at 10x the real rate, numbers far ahead and increasing
        clock.t += 0.0033
        assert g.check(1, 2**40 + i) == "jump"
        if i % 10 == 9:
            real += 1
            assert g.check(1, real) is None


def test_a_sender_that_really_skipped_ahead_is_followed_again_after_confirm_s():
    clock = FakeClock()
    g = codec.SequenceGuard(max_jump=90, confirm_s=0.5, clock=clock)
    g.check(1, 10)
    out = []
    for k in range(30):  # 30 Hz after an outage of 1 000 frames
        clock.t += 1 / 30
        out.append(g.check(1, 1010 + k))
    assert out[0] == "jump" and out[-1] is None and out.index(None) == 15  # 0.5 s of the new run


def test_a_number_forged_ahead_before_the_first_real_one_is_outlived_by_the_real_stream():
    clock = FakeClock()
    g = codec.SequenceGuard(max_jump=90, confirm_below_s=1.0, clock=clock)
    assert g.check(1, 2**40) is None  # the forger got in first: its number is the sender's last
    out = []
    for k in range(40):  # the real frames, 20 Hz from 0
        clock.t = 0.05 * k
        out.append(g.check(1, k))
    assert out[:20] == ["stale"] * 20 and out[20:] == [None] * 20  # followed again after 1 s of an in-order run
    assert g.check(1, 2**40 + 1) == "jump"  # and the forger's numbers are now the ones far ahead


def test_lock_step_resends_of_one_frame_re_anchor_a_poisoned_guard():
    clock = FakeClock()
    g = codec.SequenceGuard(max_jump=90, clock=clock)
    g.check(1, 2**40)
    got = []
    for k in range(4):  # the twin waits for an answer and resends its frame every 0.5 s
        clock.t = 0.5 * k
        got.append(g.check(1, 0))
    assert got == ["stale", "stale", None, "stale"] and g.check(1, 1) is None


def test_old_frames_replayed_while_the_real_stream_waits_in_lock_step_are_never_adopted():
    clock = FakeClock()
    g = codec.SequenceGuard(max_jump=90, clock=clock)
    for s in range(500):
        g.check(1, s)
    for i in range(400):  # a replay of old frames at 100 Hz; the twin resends frame 499 every 0.5 s
        clock.t = 0.01 * i
        assert g.check(1, 5 + i) == "stale"
        if i % 50 == 49:
            assert g.check(1, 499) == "stale"
    assert g.check(1, 500) is None  # the car's answer came: the real stream goes on


def test_a_resend_of_the_last_number_ends_a_run_forged_ahead():
    clock = FakeClock()
    g = codec.SequenceGuard(max_jump=90, confirm_s=0.5, clock=clock)
    g.check(1, 10)
    for i in range(100):  # a forged run far ahead at 100 Hz while the lock-step twin resends frame 10 every 0.4 s
        clock.t = 0.01 * i
        assert g.check(1, 2**40 + i) == "jump"
        if i % 40 == 39:
            assert g.check(1, 10) == "stale"
    assert g.check(1, 11) is None


def test_status_documents_keep_only_known_fields_of_the_right_type():
    d = codec.DropCounter()
    ok = {"state": "running", "policy": "stanley", "watchdog": None, "watchdog_trips": 2, "drops": {"cmd:stale": 3},
          "compute_ms": {"p50": 1.5, "p99": None, "n": 4}, "unknown": object.__name__}
    assert codec.decode_status(codec.encode_status(ok), d) == {k: v for k, v in ok.items() if k != "unknown"}
    raw = lambda text: m.serialize(m.text(text), codec.STRING_T)  # noqa: E731
    bad = ['{"watchdog_trips": NaN}', '{"drops": ["x"]}', '{"watchdog_trips": -1}', '{"watchdog_trips": true}',
           '{"frames": 1e400}', '{"drops": {"a": 1.5}}', '{"state": 7}', '{"t": Infinity}', '{"policy": "%s"}' % ("x" * 300)]
    for text in bad:
        assert codec.decode_status(raw(text), d) is None, text
    assert d["status:field"] == len(bad)
    assert codec.decode_status(raw("[1, 2]"), d) is None and codec.decode_status(raw("{"), d) is None
    assert codec.decode_status(raw(json.dumps({"state": "x" * 70_000})), d) is None and d["status:size"] == 1


def _path_with_frame_id(n: int, frame_id: str) -> bytes:
    g = m.typestore().types
    head = m.header(1.0, frame_id)
    q = g["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    poses = [g["geometry_msgs/msg/PoseStamped"](header=head, pose=g["geometry_msgs/msg/Pose"](
        position=g["geometry_msgs/msg/Point"](x=float(i), y=-0.5 * i, z=float(i % 2)), orientation=q)) for i in range(n)]
    return m.serialize(g[codec.PATH_T](header=head, poses=poses), codec.PATH_T)


@pytest.mark.parametrize("frame_id", ["m", "map", "odom", "a_longer_frame_name"])
def test_the_fast_map_decoder_reads_what_rosbags_writes(frame_id):
    data = _path_with_frame_id(7, frame_id)
    pts = codec.map_points(data)
    ref = m.deserialize(data, codec.PATH_T)
    assert np.array_equal(pts, [[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in ref.poses])


def test_maps_are_bounded_before_they_are_read():
    d = codec.DropCounter()
    rng = np.random.default_rng(0)
    xy = np.cumsum(rng.normal(size=(codec.MAX_MAP_POINTS, 2)) * 0.02, axis=0)
    back = codec.decode_map(codec.encode_map(xy, np.zeros(len(xy)), 0.0), d)
    assert back is not None and np.allclose(back.xy, xy)  # the largest map a route may have
    too_many = np.zeros((codec.MAX_MAP_POINTS + 1, 2))
    assert codec.decode_map(codec.encode_map(too_many, np.zeros(len(too_many)), 0.0), d) is None
    assert codec.decode_map(bytes(codec.MAX_MAP_BYTES + 1), d) is None
    assert d["map:size"] == 2
    data = _path_with_frame_id(3, "map")  # poses whose frame ids differ: not a layout the fast decoder reads
    two_ids = data[:-(56 + 16)] + _path_with_frame_id(2, "mapx")[-(56 + 16 + 8):]
    assert isinstance(codec.map_points(two_ids), str)
    assert codec.map_points(b"\x00\x01\x00\x00" + bytes(40)) in ("decode", "size", "layout")
    whole = _path_with_frame_id(3, "map")
    for cut in range(len(whole)):  # every truncation of a real map is refused, none raises
        assert isinstance(codec.map_points(whole[:cut]), str), cut
    short = b"\x00\x01\x00\x00" + bytes(8) + b"\x09" + bytes(16)  # a frame id whose padding runs past the end
    assert codec.map_points(short) == "decode"
    nan = codec.encode_map(np.array([[0.0, 0.0], [math.nan, 1.0]]), np.zeros(2), 0.0)
    assert codec.decode_map(nan, d) is None and d["map:nonfinite"] == 1


def test_the_twin_refuses_commands_for_frames_it_never_sent():
    inbox = CommandInbox()
    for seq in range(3):
        inbox.sent(seq)
    assert inbox.offer(2**40, 0, (0.0, 0.0), 0) == "unsent"
    assert inbox.offer(1, 0, (0.1, 0.2), 0) is None and inbox.offer(2, 0, (0.1, 0.2), 0) is None
    assert inbox.offer(2, 0, (0.1, 0.2), 0) == "duplicate" and inbox.duplicates == 1  # the car's repeat: no drop
    assert inbox.offer(2, 0, (0.9, 0.2), 0) == "stale" and inbox.cmd == (0.1, 0.2)  # another answer to frame 2
    assert inbox.offer(1, 0, (0.1, 0.2), 0) == "stale"  # an older frame's, reordered
    inbox.sent(3)
    assert inbox.offer(3, 0, (0.3, 0.2), 0) is None and inbox.cmd == (0.3, 0.2)


def _attacker(port: int, timeout_s: float = 120.0):
    """A third peer on the session's link, once the twin listens (a peer's connect at open is not retried)."""
    import time

    import zenoh

    from snowlane.hil.keys import Keys
    from snowlane.hil.link import Peers

    deadline = time.monotonic() + timeout_s
    while True:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        z = zenoh.open(conf)
        peers = Peers(z, Keys().all_alive)
        for _ in range(20):
            if peers.is_alive("twin"):
                return z
            time.sleep(0.1)
        z.close()
        assert time.monotonic() < deadline, "the twin never listened"


class _LiveSession:
    """A lock-step ``hil session`` in a thread and a third peer on its link, once the twin steps: ``.z`` (the
    peer's session), ``.ids`` (the twin's and the car's sender numbers, sniffed from their liveliness tokens),
    ``.result`` (the session's summary, after the ``with``)."""

    def __init__(self, twin, car):
        import threading

        from snowlane.hil.session import SessionConfig, free_port, run_session
        from snowlane.hil.twin_node import TwinNodeConfig

        port, self.result = free_port(), {}
        self.thread = threading.Thread(target=lambda: self.result.update(
            run_session(twin, TwinNodeConfig(progress=False), car, SessionConfig(port=port), quiet=True)))
        self.port = port

    def __enter__(self):
        import threading

        from snowlane.hil.keys import Keys
        from snowlane.hil.link import Peers

        self.thread.start()
        k = Keys()
        self.z = _attacker(self.port)
        peers = Peers(self.z, k.all_alive)
        running = threading.Event()
        self._sub = self.z.declare_subscriber(k.status("twin"), lambda s: running.set())
        assert running.wait(120), "the session never started"
        with peers.lock:
            self.ids = {"twin": next(iter(peers.alive["twin"])), "car": next(iter(peers.alive["car"]))}
        return self

    def __exit__(self, *exc):
        self.thread.join(300)
        self.z.close()


@pytest.mark.slow
def test_forged_and_oversized_messages_leave_the_car_driving():
    """The messages that used to stop the car, sent by a third peer with the real nodes' sender numbers
    (sniffed from their liveliness tokens) and with a sender of its own."""
    import time

    import zenoh

    from snowlane.hil.car import CarNodeConfig
    from snowlane.hil.keys import Keys
    from snowlane.hil.twin import TwinConfig
    from snowlane.real.devices import T265Pose

    twin = TwinConfig(town="alder", seed=700_000_321, duration_s=10.0, camera_size=128)
    car = CarNodeConfig(policy="stanley", frame_timeout_s=2.0, odom_timeout_s=2.0)  # only a poisoned stream trips them
    k = Keys()
    with _LiveSession(twin, car) as live:
        z, twin_id, car_id = live.z, live.ids["twin"], live.ids["car"]
        # BLOCK: under the default (DROP) this peer's own queue, full of the big map's fragments on a busy
        # machine, drops the messages put after it before they leave (seen in CI: no `cmd:sender` drop)
        put = lambda key, payload, **att: z.put(key, payload, attachment=codec.attachment(**att),  # noqa: E731
                                               congestion_control=zenoh.CongestionControl.BLOCK)
        status = lambda text: m.serialize(m.text(text), codec.STRING_T)  # noqa: E731
        put(k.status("car"), status('{"watchdog_trips": NaN}'), seq=1, wall_ns=0, sender=car_id)
        put(k.status("car"), status('{"drops": ["x"]}'), seq=2, wall_ns=0, sender=car_id)
        put(k.cmd, codec.encode_command(1.0, 1.0, 0.0), seq=2**40, wall_ns=0, ref=2**40, sender=car_id)
        put(k.odom, codec.encode_pose(T265Pose(0.0, 5.0, 5.0, 1.0, 0, 0, 0, 3)), seq=2**40, wall_ns=0, episode=0,
            sender=twin_id)
        frame = codec.encode_image(np.zeros((128, 128, 3), np.uint8), 0.0)
        for i in range(10):
            put(k.camera, frame, seq=2**40 + i, wall_ns=0, ref=2**40, sender=twin_id)
        big = np.zeros((100_000, 2))
        put(k.map, codec.encode_map(big, np.zeros(len(big)), 0.0), seq=1, wall_ns=0, episode=1, sender=twin_id)
        put(k.status("twin"), status('{"state": "done"}'), seq=1, wall_ns=0, sender=12345)  # an outsider's own id
        put(k.cmd, codec.encode_command(-1.0, 1.0, 0.0), seq=1, wall_ns=0, ref=0, sender=12345)
        time.sleep(0.5)
    res = live.result
    assert res["exit_codes"] == {"twin": 0, "car": 0} and res["ended"] == "duration"
    assert res["failsafe_trips"] == 0 and res["watchdog_trips"] == 0
    twin_drops, car_drops = res["twin"]["drop_reasons"], res["car"]["drop_reasons"]
    assert twin_drops.get("cmd:unsent") == 1 and twin_drops.get("status/car:field") == 2
    assert twin_drops.get("cmd:sender") == 1 and "cmd:stale" not in twin_drops
    # forged far ahead in number (and stamped at 0 s: once the sim has run a second, the stamp gate drops them first)
    assert car_drops.get("t265/odom:jump", 0) + car_drops.get("t265/odom:stamp", 0) == 1
    assert car_drops.get("camera/image:jump", 0) + car_drops.get("camera/image:stamp", 0) == 10
    assert car_drops.get("map:size") == 1 and car_drops.get("status/twin:sender") == 1
    assert "camera/image:stale" not in car_drops and "t265/odom:stale" not in car_drops
    assert res["twin"]["commands"] >= 295  # every frame of the 10 s (300) but the start was answered


def test_under_access_control_an_unauthorised_peer_can_neither_command_nor_feed_the_car(tmp_path):
    """Mutual TLS on loopback with certificates made here (the `cryptography` package): the intruder holds a
    certificate of the same authority, so TLS lets it in; the access-control rules stop what it sends."""
    import time

    import zenoh

    from snowlane.hil.keys import Keys
    from snowlane.hil.security import make_certificates, tls_config
    from snowlane.hil.session import free_port

    certs = make_certificates(tmp_path, ("twin", "car", "intruder"))
    endpoint = f"tls/localhost:{free_port()}"
    open_ = lambda role: zenoh.open(zenoh.Config.from_json5(json.dumps(tls_config(certs, role, endpoint))))  # noqa: E731
    k = Keys()
    twin = open_("twin")
    car, intruder = open_("car"), open_("intruder")
    try:
        at_twin, at_car = [], []
        twin.declare_subscriber(k.cmd, lambda s: at_twin.append(bytes(s.payload)))
        car.declare_subscriber(k.camera, lambda s: at_car.append(bytes(s.payload)))
        intruder_hears = []
        intruder.declare_subscriber(k.camera, lambda s: intruder_hears.append(bytes(s.payload)))
        time.sleep(1.0)
        for _ in range(3):
            car.put(k.cmd, b"car")
            intruder.put(k.cmd, b"intruder")
            twin.put(k.camera, b"frame")
            intruder.put(k.camera, b"forged")
            time.sleep(0.1)
        time.sleep(0.5)
        assert at_twin == [b"car"] * 3 and at_car == [b"frame"] * 3
        assert b"frame" not in intruder_hears  # it may not even listen (it hears only its own puts)
    finally:
        for z in (intruder, car, twin):
            z.close()


@pytest.mark.slow
def test_a_session_runs_over_mutual_tls_with_access_control():
    from snowlane.hil.car import CarNodeConfig
    from snowlane.hil.session import SessionConfig, run_session
    from snowlane.hil.twin import TwinConfig
    from snowlane.hil.twin_node import TwinNodeConfig

    res = run_session(TwinConfig(town="alder", seed=700_000_222, duration_s=2.0, camera_size=128),
                      TwinNodeConfig(progress=False), CarNodeConfig(policy="stanley"), SessionConfig(secure=True),
                      quiet=True)
    assert res["exit_codes"] == {"twin": 0, "car": 0} and res["ended"] == "duration"
    assert res["drops"] == {} and res["latency_ms"]["n"] == 60


# ---------------------------------------------------------------------------- property-based fuzzing
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from snowlane.real.devices import T265Pose  # noqa: E402

_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
_json = st.recursive(st.none() | st.booleans() | _floats | st.integers(-2**70, 2**70) | st.text(max_size=40),
                     lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=16), inner, max_size=6),
                     max_leaves=12)
_status_doc = st.dictionaries(st.sampled_from(sorted(codec.STATUS_FIELDS) + ["other"]), _json, max_size=8)


def _status_bytes(doc) -> bytes:
    return m.serialize(m.text(json.dumps(doc, allow_nan=True)), codec.STRING_T)


_valid = st.one_of(
    st.builds(lambda h, w, v: codec.encode_image(np.full((h, w, 3), v, np.uint8), 0.0),
              st.integers(1, 24), st.integers(1, 24), st.integers(0, 255)),
    st.builds(lambda x, y, yaw, t: codec.encode_pose(T265Pose(t, x, y, yaw, 0.0, 0.0, 0.0, 3)), _floats, _floats,
              st.floats(-1e6, 1e6), st.floats(0, 1e6)),
    st.builds(codec.encode_command, _floats, _floats, st.floats(0, 1e6)),
    st.builds(lambda n, v: codec.encode_map(np.full((n, 2), v), np.zeros(n), 0.0), st.integers(0, 40), _floats),
    st.builds(codec.encode_clock, st.floats(0, 1e6)),
    st.builds(lambda v: codec.encode_array(v, ("d", "phi", "v", "c0", "c1", "c2", "c3")),
              st.lists(_floats, min_size=7, max_size=7)),
    _status_doc.map(_status_bytes),
)


def _mutate(data: bytes, cuts, flips) -> bytes:
    b = bytearray(data)
    for pos, val in flips:
        if b:
            b[pos % len(b)] = val
    if cuts is not None and b:
        b = b[: cuts % (len(b) + 1)]
    return bytes(b)


payloads = st.one_of(st.binary(max_size=512), _valid,
                     st.builds(_mutate, _valid, st.none() | st.integers(0, 10**6),
                               st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=4)))
DECODERS = [lambda b, d: codec.decode_image(b, 0, d), lambda b, d: codec.decode_pose(b, 0, d), codec.decode_command,
            codec.decode_imu, codec.decode_map, codec.decode_clock, codec.decode_status,
            lambda b, d: codec.decode_mono(b, d, "debug/attention"),
            lambda b, d: codec.decode_array(b, ("d", "phi", "v", "c0", "c1", "c2", "c3"), d, "policy/inputs")]


@settings(max_examples=400, deadline=None)
@given(payloads)
def test_decoders_never_raise_and_return_only_valid_values(data):
    d = codec.DropCounter()
    for decode in DECODERS:
        out = decode(data, d)
        if out is None:
            continue
        if isinstance(out, tuple):  # commands, IMU
            assert all(math.isfinite(v) for v in out)
        elif isinstance(out, np.ndarray):
            assert out.dtype == np.uint8 or np.all(np.isfinite(out))
        elif isinstance(out, float):
            assert math.isfinite(out) or out >= 0
        elif isinstance(out, dict):  # a status document: only known fields, each of its type
            assert set(out) <= set(codec.STATUS_FIELDS)
            assert all(codec._valid_field(codec.STATUS_FIELDS[k], v) for k, v in out.items())


@settings(max_examples=300, deadline=None)
@given(_status_doc)
def test_status_documents_either_pass_whole_and_typed_or_are_dropped(doc):
    d = codec.DropCounter()
    out = codec.decode_status(_status_bytes(doc), d)
    if out is None:
        assert sum(d.values()) == 1
    else:
        assert out == {k: v for k, v in doc.items() if k in codec.STATUS_FIELDS}


@pytest.mark.slow
def test_fuzzed_messages_on_every_key_of_a_live_session_crash_nothing():
    """Hypothesis drives a third Zenoh peer that puts generated payloads and attachments (the real nodes' sender
    numbers, so they reach the decoders) on every key of a running lock-step session."""
    from snowlane.hil.car import CarNodeConfig
    from snowlane.hil.keys import Keys
    from snowlane.hil.twin import TwinConfig

    k = Keys()
    sent = {"n": 0}
    with _LiveSession(TwinConfig(town="alder", seed=700_000_456, duration_s=30.0, camera_size=96),
                      CarNodeConfig(policy="stanley")) as live:
        z, ids = live.z, live.ids
        keys = [(k.camera, "twin"), (k.odom, "twin"), (k.imu, "twin"), (k.map, "twin"), (k.clock, "twin"),
                (k.status("twin"), "twin"), (k.cmd, "car"), (k.inputs, "car"), (k.status("car"), "car"),
                (k.desnowed, "car"), (k.attention, "car")]

        @settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
        @given(st.sampled_from(keys), payloads, st.integers(0, 2**64 - 1), st.integers(-1, 2**63), st.integers(0, 2**32 - 1),
               st.booleans(), st.binary(max_size=64))
        def send(key_node, payload, seq, ref, episode, good_attachment, junk):
            key, node = key_node
            att = codec.attachment(seq, 0, ref, 0, episode, ids[node]) if good_attachment else junk
            z.put(key, payload, attachment=att)
            sent["n"] += 1

        send()
    res = live.result
    assert sent["n"] >= 300
    assert res["exit_codes"] == {"twin": 0, "car": 0} and res["ended"] == "duration"
    reasons = set(res["twin"]["drop_reasons"]) | set(res["car"]["drop_reasons"])
    assert "cmd:error" not in reasons and not any(r.endswith(":error") for r in reasons), reasons  # no handler raised
    assert sum(res["twin"]["drop_reasons"].values()) + sum(res["car"]["drop_reasons"].values()) > 100
