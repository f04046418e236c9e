import math

import numpy as np
import pytest

from snowlane.hil import codec
from snowlane.real.trackmap import MapAidedInputs, TrackMap


def straight(n=301, junction_from=None):
    xs = np.linspace(0.0, 6.0, n)
    xy = np.c_[xs, np.zeros(n)]
    j = np.zeros(n, bool) if junction_from is None else xs >= junction_from
    return TrackMap(xy, j)


def test_projection_signs_and_cubic():
    m = straight()
    k, d, phi = m.project(1.0, 0.05, 0.1)
    assert m.xy[k, 0] == pytest.approx(1.0) and d == pytest.approx(0.05) and phi == pytest.approx(0.1)
    c = m.coefficients(1.0, 0.05, 0.0, k)
    assert c == pytest.approx([-0.05, 0.0, 0.0, 0.0], abs=1e-9)  # the line is 5 cm to the car's right
    arc = np.linspace(0, math.pi / 2, 400)
    m = TrackMap(np.c_[np.sin(arc), 1 - np.cos(arc)], np.zeros(400, bool))  # left turn, radius 1
    k, d, phi = m.project(0.0, 0.0, 0.0)
    assert m.coefficients(0.0, 0.0, 0.0, k, lookahead_m=0.5)[2] == pytest.approx(0.5, abs=0.05)  # c2 = kappa/2


def test_perception_pulls_the_t265_drift_out_and_the_map_serves_junctions():
    aid = MapAidedInputs(gain=0.2)
    aid.set_map(straight(junction_from=4.0))
    drift = 0.06  # the T265 thinks the car is 6 cm further left than it is (within the gate)
    for k in range(60):
        x = 1.0 + 0.03 * k
        d, phi, c, from_map = aid((x, 0.05 + drift, 0.0), 0.05, 0.0, np.array([-0.05, 0, 0, 0]))
        assert not from_map and d == 0.05  # outside junctions: perception
    assert aid.offset[1] == pytest.approx(-drift, abs=0.005)
    d, phi, c, from_map = aid((3.9, 0.05 + drift, 0.0), 0.3, 0.2, np.zeros(4))  # junction 0.1 m ahead
    assert from_map and d == pytest.approx(0.05, abs=0.01) and phi == pytest.approx(0.0, abs=0.01)


def test_map_messages_round_trip_and_bad_ones_are_dropped():
    drops = codec.DropCounter()
    m = straight(junction_from=3.0)
    back = codec.decode_map(codec.encode_map(m.xy, m.junction, 0.0), drops)
    assert np.allclose(back.xy, m.xy) and np.array_equal(back.junction, m.junction)
    assert codec.decode_map(b"\x00\x01garbage", drops) is None
    assert codec.decode_map(codec.encode_map(m.xy[:1], m.junction[:1], 0.0), drops) is None
    assert dict(drops) == {"map:decode": 1, "map:size": 1}
    with pytest.raises(ValueError, match="track map"):
        TrackMap(np.zeros((1, 2)), np.zeros(1, bool))


def test_along_track_follows_the_t265_velocity_not_its_drifting_position():
    from snowlane.real.trackmap import AlongTrack

    t = np.linspace(0, np.pi, 800)  # a half circle of radius 3 m, then the car drives it at 1 m/s
    xy = np.c_[3 * np.sin(t), 3 - 3 * np.cos(t)]
    track = TrackMap(xy, np.zeros(len(xy), bool))
    along = AlongTrack(track)
    rng = np.random.default_rng(0)
    drift = np.zeros(2)
    along.start(*xy[0])
    for k in range(1, 900):  # 200 Hz for 4.5 s
        s_true = k * 0.005
        th = s_true / 3
        pos, vel = np.array([3 * np.sin(th), 3 - 3 * np.cos(th)]), np.array([np.cos(th), np.sin(th)])
        drift += rng.normal(0, 0.05 * np.sqrt(0.005), 2)  # 5 % of distance: the position would be far off
        along.advance(k * 0.005, *(vel + rng.normal(0, 0.02, 2)))
        if k % 100 == 0:
            assert abs(along.s - s_true) < 0.02
            k_drift = int(np.argmin(np.hypot(*(xy - (pos + drift)).T)))
    assert abs(track.s[k_drift] - s_true) > abs(along.s - s_true)  # the drifting position is the worse guide


def test_a_new_episode_starts_the_t265_where_the_car_is():
    """The old episode's last T265 samples are made before the tracker restarts: the jump to the new start is no
    distance travelled, so it adds no drift."""
    from snowlane.hil.twin import TwinConfig, TwinCore

    core = TwinCore(TwinConfig(town="alder", seed=700_000_010, duration_s=30.0, camera_size=64))
    try:
        for _ in range(600):
            core.step((1.0 * -0.65, 0.6 * 0.8))  # full lock: the car leaves the lane within seconds
            if core.episode == 1:
                break
        assert core.episode == 1
        core.step((0.0, 0.0))
        p, st = core.poses[-1], core.env.state
        assert np.hypot(p.x - st.x, p.y - st.y) < 0.03
    finally:
        core.close()


def test_no_sample_of_the_old_route_reaches_the_new_one_through_the_t265s_latency(tmp_path):
    """Under a T265 with output latency, the samples still on their way when a route ends are the old episode's
    (delivered before the split). One of them delivered after it started the car's along-track position on the
    old route: 10 m off, and a HIL session under jetracer-tatami departed 13 times a minute after its first route."""
    import dataclasses

    from snowlane.hil.twin import TwinConfig, TwinCore
    from snowlane.sim.reality import TATAMI

    profile = dataclasses.replace(TATAMI, t265=dataclasses.replace(TATAMI.t265, latency_s=0.05, gap_rate_hz=0.0))
    (tmp_path / "late.json").write_text(profile.to_json())
    core = TwinCore(TwinConfig(town="alder", seed=700_000_010, duration_s=30.0, camera_size=64,
                               reality=str(tmp_path / "late.json")))
    try:
        t_end, before = None, []
        for _ in range(600):
            before = [p for p in core.poses]
            core.step((1.0 * -0.65, 0.6 * 0.8))  # full lock: the car leaves the lane within seconds
            if core.episode == 1:
                t_end = core.t
                break
        assert t_end is not None and core.episode_split is not None
        old, new = core.poses[:core.episode_split], core.poses[core.episode_split:]
        assert old and max(p.stamp_s for p in old) > t_end - 0.01  # the old route's samples up to its end
        assert all(p.stamp_s >= t_end - 1e-9 for p in new)
        start = core.env.state
        later = list(new)
        for _ in range(6):  # 0.2 s at rest: the new route's samples arrive, 50 ms late
            core.step((0.0, 0.0))
            later += core.poses
        assert len(later) > 10 and before  # (the old route delivered samples before its end too)
        assert max(np.hypot(p.x - start.x, p.y - start.y) for p in later) < 0.03
    finally:
        core.close()


def _bend(radius=1.0, straight_m=2.0, n=2000):
    """A straight, then a 90-degree left turn of ``radius``, then a straight (points every ~2.5 mm)."""
    s = np.linspace(0.0, straight_m, n // 2)
    arc = np.linspace(0.0, math.pi / 2, n // 2)[1:]
    xy = np.r_[np.c_[s, np.zeros_like(s)], np.c_[straight_m + radius * np.sin(arc), radius * (1 - np.cos(arc))]]
    return TrackMap(xy, np.zeros(len(xy), bool))


def test_the_map_measures_curvature_and_steers_sharp_curves():
    m = _bend(radius=1.0)
    assert np.abs(m.kappa[len(m.xy) // 2 + 50: -50]).mean() == pytest.approx(1.0, rel=0.05)
    assert np.abs(m.kappa[: len(m.xy) // 2 - 100]).max() < 1e-6
    aid = MapAidedInputs()
    aid.set_map(m)
    straight_ahead = aid((0.5, 0.0, 0.0), 0.0, 0.0, np.zeros(4))
    assert not straight_ahead[3]
    # 0.5 m before the bend the camera would still see it, but the map takes over within the window
    x, y, yaw = 1.5, 0.01, 0.0
    d, phi, c, from_map = aid((x, y, yaw), 0.01, 0.0, np.zeros(4))  # the perception agrees: the curve decides
    assert from_map and d == pytest.approx(0.01, abs=1e-3) and phi == pytest.approx(0.0, abs=0.01)
    assert np.polyval(c[::-1], 1.0) > 0.05  # the map's centreline 1 m ahead is to the left
    assert aid((x + 0.03, y, yaw), 0.01, 0.1, np.zeros(4))[3]  # a heading error within the gate: not pulled in
    assert aid.offset[2] == 0.0 and aid.refused == 0
    gentle = MapAidedInputs(curve_kappa=0.7)
    wide = _bend(radius=3.0)
    gentle.set_map(wide)
    k = len(wide.xy) * 3 // 4  # on the arc, on the line: the perception agrees
    assert not gentle((*wide.xy[k], wide.theta[k]), 0.0, 0.0, np.zeros(4))[3]  # a 3 m radius is the camera's


def test_perception_that_disagrees_with_the_map_is_refused_then_the_map_reanchors():
    aid = MapAidedInputs(gate_max_frames=10)
    aid.set_map(straight())
    for k in range(5):  # the camera saw another road: 25 cm off for five frames
        d, phi, c, from_map = aid((1.0 + 0.03 * k, 0.0, 0.0), 0.25, 0.0, np.array([-0.25, 0, 0, 0]))
        assert from_map and d == pytest.approx(0.0, abs=1e-9)
    assert aid.refused == 5 and np.all(aid.across == 0.0) and aid.offset[2] == 0.0  # nothing pulled
    assert not aid((1.2, 0.0, 0.0), 0.0, 0.0, np.zeros(4))[3] and aid.gated == 0  # agreement again: perception
    for k in range(11):  # the map pose is what was wrong: after gate_max_frames, the map is re-anchored
        d, phi, c, from_map = aid((1.3 + 0.03 * k, 0.0, 0.0), 0.2, 0.0, np.array([-0.2, 0, 0, 0]))
    assert aid.reanchored == 1 and not from_map and d == 0.2
    assert aid((1.65, 0.0, 0.0), 0.2, 0.0, np.zeros(4))[3] is False  # the map now agrees with the camera


def test_through_a_t265_gap_the_map_position_is_carried_to_the_frame_by_the_estimated_speed():
    m = straight()  # along x, 2 cm points
    aid = MapAidedInputs()
    aid.set_map(m)
    for k in range(100):  # 0.5 s at 1 m/s, 200 Hz
        t = k * 0.005
        aid.odometry(t, t, 0.0, 1.0, 0.0)
    last = 99 * 0.005
    for gap_s in (0.1, 0.25):  # frames in a T265 gap: the car moved on, no sample says so yet
        aid((last + gap_s, 0.0, 0.0), 0.0, 0.0, np.zeros(4), stamp_s=last + gap_s, speed=1.0)
        assert m.s[m.index] == pytest.approx(last + gap_s, abs=0.021)
        aid((last + gap_s, 0.0, 0.0), 0.0, 0.0, np.zeros(4))  # without the stamp: where the last sample left it
        assert m.s[m.index] == pytest.approx(last, abs=0.021)
    aid.odometry(last + 0.3, last + 0.3, 0.0, 1.0, 0.0)  # the next sample folds the gap in; the carry added nothing
    assert aid.along.s == pytest.approx(last + 0.3, abs=0.021)
