import numpy as np
import pytest

from snowlane.hil import codec
from snowlane.hil.faults import FaultSpec, FaultyPublisher, parse_fault
from snowlane.hil.keys import Keys
from snowlane.real.devices import T265Pose


def test_round_trips_are_lossless():
    d = codec.DropCounter()
    img = np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8)
    f = codec.decode_image(codec.encode_image(img, 1.25), 7, d)
    assert np.array_equal(f.image, img) and f.stamp_s == 1.25 and f.seq == 7
    p = T265Pose(2.0, 1.5, -0.5, 0.3, 0.5, 0.1, 0.2, 1, 9)
    q = codec.decode_pose(codec.encode_pose(p), 9, d)
    assert (q.x, q.y, q.yaw, q.confidence) == pytest.approx((1.5, -0.5, 0.3, 1))
    assert codec.decode_command(codec.encode_command(0.5, -0.25, 3.0), d) == pytest.approx((0.5, -0.25, 3.0))
    assert codec.decode_imu(codec.encode_imu(T265Pose(0, 0, 0, 0, 0, 0, 0.2, 3, ax=1.5, ay=-0.5)), d) == \
        pytest.approx((1.5, -0.5, 0.2))
    meta = codec.parse_attachment(codec.attachment(5, 123, ref=4, compute_us=77, episode=2))
    assert (meta.seq, meta.wall_ns, meta.ref, meta.compute_us, meta.episode) == (5, 123, 4, 77, 2)
    assert codec.parse_attachment(codec.attachment(5, 123)).ref == -1 and codec.parse_attachment(b"short") is None
    assert not d


def test_bad_network_input_is_dropped_and_counted_never_raised():
    d = codec.DropCounter()
    rng = np.random.default_rng(1)
    good = [codec.encode_image(np.zeros((8, 8, 3), np.uint8), 0.0), codec.encode_pose(T265Pose(0, 0, 0, 0, 0, 0, 0, 3)),
            codec.encode_command(0.1, 0.1, 0.0), codec.encode_status({"a": 1})]
    for _ in range(150):
        for g in good:
            b = bytearray(g)
            if rng.random() < 0.5:
                b = b[: int(rng.integers(0, len(b)))]
            else:
                for i in rng.integers(0, len(b), size=3):
                    b[i] = int(rng.integers(256))
            codec.decode_image(bytes(b), 0, d)
            codec.decode_pose(bytes(b), 0, d)
            codec.decode_command(bytes(b), d)
            codec.decode_status(bytes(b), d)
            codec.decode_clock(bytes(b), d)
    assert sum(d.values()) > 500
    d = codec.DropCounter()
    assert codec.decode_command(codec.encode_command(float("nan"), 0.0, 0.0), d) is None
    assert codec.decode_command(codec.encode_command(1.5, 0.0, 0.0), d) is None
    assert codec.decode_pose(codec.encode_pose(T265Pose(0, float("inf"), 0, 0, 0, 0, 0, 3)), 0, d) is None
    assert dict(d) == {"cmd:nonfinite": 1, "cmd:range": 1, "t265/odom:nonfinite": 1}
    assert d.per_key() == {"cmd": 2, "t265/odom": 1}


def test_a_stamp_out_of_its_stream_is_refused_until_the_stream_really_moved():
    wall = [0.0]
    gate = codec.StampGate(1.0, 1.0, confirm=3, confirm_s=0.5, clock=lambda: wall[0])
    assert gate.check(7, 10.0) is None and gate.check(7, 10.5) is None  # in order, a 0.5 s gap
    assert gate.check(7, 9.8) is None and gate.last[7] == 10.5  # a late one within the window: the newest stays
    assert gate.check(7, 2.0**31) == "stamp" and gate.check(7, -5.0) == "stamp"  # a flipped bit either way
    assert gate.check(7, 10.51) is None  # the stream goes on
    for k in range(5):  # a burst continuing a jump, all at once: refused however long
        assert gate.check(7, 100.0 + 0.005 * k) == "stamp"
    assert gate.check(8, 500.0) is None  # another sender has its own stream
    wall[0] = 1.0  # the device restarted its clock: a run in order, lasting, is followed again
    verdicts = []
    for k in range(3):
        wall[0] += 0.3
        verdicts.append(gate.check(7, 0.1 * k))
    assert verdicts == ["stamp", "stamp", None] and gate.last[7] == pytest.approx(0.2)
    wall[0] += 1.0  # a lock-step resend of one refused message counts for its run
    assert [gate.check(7, 50.0) for _ in range(2)] == ["stamp", "stamp"]
    wall[0] += 0.6
    assert gate.check(7, 50.0) is None


def test_keys_live_under_the_car_id():
    k = Keys("car_7")
    assert k.camera == "snowlane/car_7/camera/image" and k.alive("twin", 255) == "snowlane/car_7/alive/twin/00000000000000ff"
    assert k.name(k.odom) == "t265/odom"
    with pytest.raises(ValueError, match="car id"):
        Keys("bad/id")


class FakePub:
    def __init__(self):
        self.sent = []

    def put(self, payload, attachment=None):
        self.sent.append(payload)


def test_fault_specs_parse_and_fail_clearly():
    s = parse_fault("cmd:drop=0.2,delay=0.05")
    assert s == FaultSpec("cmd", drop=0.2, delay=0.05)
    for bad, msg in (("cmd", "KEY:FAULT"), ("cmd:explode=1", "unknown"), ("cmd:drop=2", "probability"),
                     ("cmd:drop=x", "number")):
        with pytest.raises(ValueError, match=msg):
            parse_fault(bad)


def test_a_delay_fault_holds_every_message_as_long_and_keeps_their_order():
    """A burst (a control period's T265 samples) sent through a delay comes out in the order it went in, none of
    it before the delay: a timer per message let bursts overtake themselves, and the car rightly dropped the
    overtaken samples as stale."""
    import time

    pub = FakePub()
    fp = FaultyPublisher(pub, FaultSpec("t265/odom", delay=0.05), seed=0)
    t0 = time.monotonic()
    for i in range(200):
        fp.put(i.to_bytes(2, "little"), b"")
    deadline = time.monotonic() + 10.0
    while len(pub.sent) < 200 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert time.monotonic() - t0 >= 0.05
    assert [int.from_bytes(m, "little") for m in pub.sent] == list(range(200)) and fp.counts["delay"] == 200


def test_faulty_publisher_drops_duplicates_reorders_and_corrupts():
    pub = FakePub()
    fp = FaultyPublisher(pub, FaultSpec("cmd", drop=0.3), seed=0)
    for i in range(1000):
        fp.put(bytes([i % 256]), b"")
    assert 250 < 1000 - len(pub.sent) < 350 and fp.counts["drop"] == 1000 - len(pub.sent)
    pub = FakePub()
    fp = FaultyPublisher(pub, FaultSpec("cmd", duplicate=1.0), seed=0)
    fp.put(b"a", b"")
    assert pub.sent == [b"a", b"a"]
    pub = FakePub()
    fp = FaultyPublisher(pub, FaultSpec("cmd", reorder=1.0), seed=0)
    for m in (b"1", b"2", b"3", b"4"):
        fp.put(m, b"")
    assert pub.sent == [b"2", b"1", b"4", b"3"]
    pub = FakePub()
    fp = FaultyPublisher(pub, FaultSpec("cmd", corrupt=1.0), seed=0)
    fp.put(bytes(100), b"")
    assert pub.sent[0] != bytes(100)
    pub = FakePub()
    fp = FaultyPublisher(pub, FaultSpec("cmd", stop=1.0), seed=0)
    fp.put(b"a", b"", sim_time_s=0.5)
    fp.put(b"b", b"", sim_time_s=1.5)
    assert pub.sent == [b"a"]


def _local_session():
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([]))
    return zenoh.open(conf)


def test_car_devices_keep_the_newest_frame_and_every_t265_sample_in_order():
    import time

    from snowlane.hil.car import ZenohCamera, ZenohOdometry

    session = _local_session()
    try:
        drops = codec.DropCounter()
        cam = ZenohCamera(session, "t/camera", drops)
        odo = ZenohOdometry(session, "t/odom", drops)
        pub_c, pub_o = session.declare_publisher("t/camera"), session.declare_publisher("t/odom")
        img = np.zeros((8, 8, 3), np.uint8)
        for seq in (1, 2, 3):  # nobody reads in between: the reader drains and keeps the newest
            pub_c.put(codec.encode_image(img + seq, seq * 0.1), attachment=codec.attachment(seq, 0, episode=1))
        for seq in (1, 2, 2, 3):  # a duplicate sample is stale
            pub_o.put(codec.encode_pose(T265Pose(seq * 0.005, seq, 0, 0, 0, 0, 0, 3)),
                      attachment=codec.attachment(seq, 0, episode=1))
        pub_o.put(b"garbage", attachment=codec.attachment(4, 0))
        time.sleep(0.2)
        meta, frame = cam.recv(1.0)  # nobody took frames 1 and 2: the newest valid one waits
        assert frame.seq == 3 and frame.image[0, 0, 0] == 3 and meta.episode == 1
        for _ in range(5):
            odo.take(odo.recv())
        assert odo.wait_for(3, 0.1) and not odo.wait_for(5, 0.01)
        assert [(e, p.x) for e, p in odo.drain()] == [(1, 1.0), (1, 2.0), (1, 3.0)]
        pub_c.put(codec.encode_image(img, 0.05), attachment=codec.attachment(2, 0))  # older than frame 3
        pub_c.put(codec.encode_image(img, 0.5))  # no attachment
        time.sleep(0.1)
        assert cam.recv(0.05) is None  # refused on arrival: nothing waits
        for seq in range(2**40, 2**40 + 10):  # a burst forged far ahead, then the real next frame
            pub_c.put(codec.encode_image(img, 0.35), attachment=codec.attachment(seq, 0, episode=1))
        for seq in range(5, 15):  # a burst in order but stamped an hour ahead (or a corrupted stamp)
            pub_c.put(codec.encode_image(img, 3600.0 + seq), attachment=codec.attachment(seq, 0, episode=1))
        pub_c.put(codec.encode_image(img + 4, 0.4), attachment=codec.attachment(4, 0, episode=1))
        time.sleep(0.2)
        meta, frame = cam.recv(1.0)  # the real frame was not pushed out
        assert frame.seq == 4 and frame.image[0, 0, 0] == 4 and drops["camera/image:jump"] == 10
        assert drops["camera/image:stamp"] == 10
        cam.wake()  # wake unblocks recv and is no frame
        assert cam.recv() is None
        assert drops["camera/image:stale"] == 1 and drops["t265/odom:stale"] == 1
        assert drops["t265/odom:decode"] == 1 and drops["camera/image:attachment"] == 1
    finally:
        session.close()
