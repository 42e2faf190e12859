"""Track geometry: ISO 3888-1 numbers, the curved road's sections, projection, CSV tracks."""

import numpy as np
import pytest

from llpl.track import curved_road, double_lane_change, load_track, read_track_csv
from llpl.track.builders import DLC_LENGTHS, DLC_OFFSET, dlc_lane_widths
from llpl.track.io import TrackFileError, write_track_csv
from llpl.track.path import Path


def test_dlc_geometry_matches_iso_3888_1(bmw):
    path = double_lane_change(speed=12.0, vehicle_width=bmw.width, lead_in=50.0)
    assert DLC_LENGTHS == (15.0, 30.0, 25.0, 25.0, 15.0, 15.0) and DLC_OFFSET == 3.5
    w1, w3, w5 = dlc_lane_widths(bmw.width)
    assert (w1, w3, w5) == pytest.approx((1.1 * 1.61 + 0.25, 1.2 * 1.61 + 0.25, 1.3 * 1.61 + 0.25))
    gates = 50.0 + np.cumsum([0.0, 15.0, 30.0, 25.0, 25.0, 30.0])
    x_of = lambda s: np.interp(s, path.s, path.x)  # noqa: E731
    for s_lo, s_hi, y_expected, width in [
        (gates[0], gates[1], 0.0, w1),  # section 1, entry lane
        (gates[2] + 0.5, gates[3] - 0.5, 3.5, w3),  # section 3, offset lane
        (gates[4] + 0.5, gates[5], 0.0, w5),  # sections 5 and 6, exit lane
    ]:
        idx = (path.x >= s_lo) & (path.x <= s_hi)
        assert np.allclose(path.y[idx], y_expected, atol=1e-3)
        assert np.allclose(2 * path.half_width[idx], width, atol=1e-6)
    assert x_of(path.length) > gates[-1]
    # continuous curvature: no jumps between samples
    assert np.max(np.abs(np.diff(path.kappa))) < 2e-3


def test_the_dlc_s_cone_lanes_are_sized_for_the_vehicle_that_drives_it():
    """load_track had always built the BMW's lanes: a wider van was judged against lanes 0.26-0.30 m too
    narrow. The centre line is the same for every width."""
    from llpl.sim.env import PathTrackingEnv
    from llpl.vehicle.params import load_vehicle

    van = load_vehicle("vw_vanagon")
    path, bmw_path = load_track("dlc", None, van.width), load_track("dlc")
    assert path.meta["vehicle_width"] == van.width and bmw_path.meta["vehicle_width"] == 1.61
    assert 2 * path.half_width.max() == pytest.approx(dlc_lane_widths(van.width)[2])
    np.testing.assert_array_equal(path.y, bmw_path.y)
    env = PathTrackingEnv(track="dlc", vehicle="vw_vanagon")
    assert env.path.meta["vehicle_width"] == van.width
    assert load_track("curved-road", None, van.width).half_width.max() == curved_road().half_width.max()


def test_curved_road_has_seven_sections_of_about_a_kilometre_at_the_papers_speeds():
    road = curved_road()
    assert road.sections == ("S1", "S2", "S3", "S4", "S5", "S6", "S7")
    assert road.length > 7000.0
    lengths, speeds, kmax = {}, {}, {}
    for label in road.sections:
        s0, s1 = road.section_range(label)
        lengths[label] = s1 - s0
        mid = road.index_at(0.5 * (s0 + s1))
        speeds[label] = road.speed[mid]
        idx = road.section == road.sections.index(label)
        kmax[label] = np.max(np.abs(road.kappa[idx]))
    assert all(900.0 <= v <= 1200.0 for v in lengths.values())
    assert [speeds[s] for s in ("S1", "S2", "S3")] == [12.0, 12.0, 12.0]
    assert [speeds[s] for s in ("S4", "S5", "S6")] == [20.0, 20.0, 20.0]
    assert speeds["S7"] < 12.0
    assert min(kmax[s] for s in ("S1", "S2", "S3", "S7")) > 4 * max(kmax[s] for s in ("S4", "S5", "S6"))
    # speed changes are ramps (|dv/dt| <= 1 m/s^2), curvature is continuous
    dv_dt = np.diff(road.speed) / 0.1 * road.speed[:-1]
    assert np.max(np.abs(dv_dt)) <= 1.0 + 1e-3  # forward-difference estimate of dv/dt = v dv/ds
    assert np.max(np.abs(np.diff(road.kappa))) < 1e-3
    # the road is the same every time
    again = curved_road()
    assert np.array_equal(road.x, again.x) and np.array_equal(road.y, again.y)


def test_projection_gives_signed_errors_and_is_incremental():
    s = np.linspace(0, 100, 101)
    path = Path.from_points(s, np.zeros_like(s))
    left = path.project(30.0, 0.7, 0.1)
    assert left.s == pytest.approx(30.0, abs=1e-6)
    assert left.e_lat == pytest.approx(0.7) and left.e_psi == pytest.approx(0.1)
    right = path.project(31.0, -0.4, -0.2, hint=left.index)
    assert right.e_lat == pytest.approx(-0.4) and right.e_psi == pytest.approx(-0.2)
    assert right.index == left.index + 10


def _nearest_by_scanning(xs, ys, px, py, hint, window):
    """The projection's definition: every segment in the window, the first of equal distances."""
    lo, hi = max(0, hint - window), min(len(xs) - 1, hint + window)
    best = (np.inf, lo, 0.0)
    for i in range(lo, hi):
        dx, dy = xs[i + 1] - xs[i], ys[i + 1] - ys[i]
        t = min(max(((px - xs[i]) * dx + (py - ys[i]) * dy) / (dx * dx + dy * dy), 0.0), 1.0)
        d2 = (xs[i] + t * dx - px) ** 2 + (ys[i] + t * dy - py) ** 2
        if d2 < best[0]:
            best = (d2, i, t)
    return best[1], best[2], np.sqrt(best[0])


def test_projection_skips_segments_but_finds_the_nearest_exactly(rng):
    """The search skips segments that the triangle inequality rules out; on paths that come back close to
    themselves (a hairpin, a spiral, the DLC) and points near and far, it returns what scanning every
    segment of the window returns, bit for bit."""
    from llpl.track import double_lane_change
    from llpl.track.path import _project

    line = np.linspace(0.0, 50.0, 51)
    turn = np.linspace(-np.pi / 2, np.pi / 2, 12)[1:-1]
    hairpin = Path.from_points(  # out along y = 0, a 1.5 m U-turn, back along y = 3
        np.r_[line, 50.0 + 1.5 * np.cos(turn), line[::-1]],
        np.r_[0 * line, 1.5 + 1.5 * np.sin(turn), 3 + 0 * line],
    )
    th = np.linspace(0, 6 * np.pi, 400)
    spiral = Path.from_points((10 + 2 * th) * np.cos(th), (10 + 2 * th) * np.sin(th))
    paths = [hairpin, spiral, double_lane_change(12.0, 1.8)]
    for path in paths:
        n = len(path)
        for _ in range(300):
            k = int(rng.integers(n))
            px, py = path.x[k] + rng.normal(0, rng.choice([0.1, 2.0, 20.0])), path.y[k] + rng.normal(0, 2.0)
            hint = int(np.clip(k + rng.integers(-30, 30), 0, n - 1))
            for h, w in ((hint, 200), (n // 2, n), (hint, 5)):
                i, t, e = _project(path.x, path.y, px, py, h, w, path.chord)
                i_ref, t_ref, d_ref = _nearest_by_scanning(path.x, path.y, px, py, h, w)
                assert (i, t, abs(e)) == (i_ref, t_ref, d_ref)


def test_circle_curvature_and_pose_at():
    th = np.linspace(0, np.pi, 200)
    path = Path.from_points(50 * np.sin(th), 50 * (1 - np.cos(th)))
    mid = slice(20, -20)
    assert np.allclose(path.kappa[mid], 1 / 50, rtol=1e-3)
    x, y, psi = path.pose_at(15.0)
    assert psi == pytest.approx(15.0 / 50, abs=2e-3)
    assert (x, y) == pytest.approx((50 * np.sin(0.3), 50 * (1 - np.cos(0.3))), abs=0.01)


def test_csv_track_roundtrip(tmp_path):
    road = double_lane_change()
    fn = tmp_path / "dlc.csv"
    write_track_csv(road, fn, every=5)
    back = read_track_csv(fn)
    assert back.sections == road.sections
    assert back.length == pytest.approx(road.length, abs=0.5)
    assert np.allclose(np.interp(back.s, road.s, road.y), back.y, atol=0.02)
    assert load_track(str(fn)).name == "dlc"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a,b\n1,2\n3,4\n", "missing column 'x'"),
        ("x,y\n0,0\n", "at least 2 rows"),
        ("x,y\n0,0\n1,zz\n2,0\n", "row 3, column 'y': 'zz' is not a number"),
        ("x,y\n0,0\n1,nan\n", "row 3, column 'y'"),
        ("x,y,speed\n0,0,10\n1,0,-3\n", "row 3, column 'speed'"),
        ("x,y\n0,0\n0,0\n1,0\n", "row 3 repeats the previous waypoint"),
        ("x,y\n0,0\n100,0\n", "row 3 is 100.0 m from the previous waypoint"),
        ("x,y,half_width\n0,0,1\n1,0,0\n", "row 3, column 'half_width'"),
        ("x,y\n0,0\n\n1,zz\n2,0\n", "row 4, column 'y': 'zz' is not a number"),  # blank line 3 counted
        ("x,y\n0,0,99\n1,0\n2,0\n", "row 2 has 3 cells, the header 2"),
        ("x,y,speed\n0,0,10\n1,0\n2,0,10\n", "row 3 has 2 cells, the header 3"),
        ("x,y,x\n0,0,5\n1,0,6\n", "column 'x' appears twice in the header"),
        ("x,y\n0,0\n1,0\n2,0\n1.5,0\n3,0\n", "row 5 turns back by 180 deg"),
        ("x,y\n0,0\n\n2,0\n1.5,0\n3,0\n", "row 5 turns back by 180 deg"),
        ("x,y\n0,0\n  ,  \n1,zz\n2,0\n", "row 4, column 'y'"),  # a line of spaces is a blank line
        # waypoints 5 cm apart that zig-zag by 2 mm: a radius of centimetres, not a road
        (
            "x,y\n"
            + "\n".join(f"{0.05 * i:.2f},{0.002 * (-1) ** (i // 20) * (i >= 100):.3f}" for i in range(200)),
            r"curves at .* 1/m \(a radius of .* m\) near row 1\d\d, more than 1 1/m.*zig-zag",
        ),
        # latitude/longitude as x, y: a few millimetres of "track"
        (
            "x,y\n" + "\n".join(f"{11.5 + 1e-5 * i:.7f},{48.1 + 1e-5 * i:.7f}" for i in range(50)),
            r"at least 2 samples .*coordinates in metres\?",
        ),
    ],
)
def test_malformed_track_csv_is_rejected_naming_the_row(tmp_path, text, message):
    fn = tmp_path / "bad.csv"
    fn.write_text(text)
    with pytest.raises(TrackFileError, match=message):
        read_track_csv(fn)


def test_a_track_csv_from_a_spreadsheet_with_a_byte_order_mark_reads(tmp_path):
    fn = tmp_path / "bom.csv"
    fn.write_text("\ufeffx,y,speed\n0,0,10\n10,0,10\n20,1,10\n", encoding="utf-8")
    path = read_track_csv(fn)
    assert path.length == pytest.approx(20.0, abs=0.2) and np.all(path.speed == 10.0)


def test_a_path_shorter_than_one_sample_step_is_refused():
    with pytest.raises(ValueError, match=r"at least 2 samples .* got 1"):
        Path.from_points([0.0, 0.05], [0.0, 0.0])
    line = Path.from_points([0.0, 10.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="at least 2 samples"):
        line.sub_path(5.0, 5.0)  # one sample: the projection would read past the end


def test_missing_track_file_is_a_clear_error(tmp_path):
    with pytest.raises(TrackFileError, match="no such track file"):
        load_track(str(tmp_path / "nope.csv"))


def test_observe_builds_the_observation_the_simulator_gives(bmw):
    """A vehicle's own control loop calls Path.observe with its pose and sensors: the same Observation the
    simulator hands a controller (projection, curvature, reference speed, section, hint)."""
    from llpl.baselines.geometric import Stanley
    from llpl.sim.rollout import rollout

    path = curved_road(("S1", "S2"), lead_in=10.0).with_speed(15.0)
    seen = []
    stanley = Stanley(bmw)

    def controller(obs):
        seen.append(obs)
        return stanley(obs)

    rollout(path, bmw, controller, duration=8.0)
    hint = -1
    for obs in seen[::25]:
        mine = path.observe(obs.t, obs.x, obs.y, obs.yaw, obs.speed, obs.yaw_rate, obs.steer, obs.accel_x,
                            obs.accel_y, hint=hint)  # fmt: skip
        assert mine._replace(path=None) == pytest.approx(obs._replace(path=None), abs=1e-9)
        assert mine.path is path
        hint = mine.index
