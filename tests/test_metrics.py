import numpy as np
import pytest

from trace_pace_addon.maps import WorldRaster
from trace_pace_addon.metrics import (TOUCH_TOLERANCE, agent_collision_rate, emd_1d, histogram,
                                      mean_abs_acceleration, obstacle_collision_rate, obstacle_disk_collision_rate,
                                      realism_emd, realism_features, waypoint_error, waypoint_error_at)

DT = 0.1


def line(start, velocity, t=51):
    return np.asarray(start, float) + np.arange(t)[:, None] * DT * np.asarray(velocity, float)


def test_two_agents_crossing_collide_and_a_bystander_does_not():
    a = line([-5, 0], [1, 0], 101)  # both reach the origin at frame 50
    b = line([0, -5], [0, 1], 101)
    c = line([0, 10], [1, 0], 101)
    pos = np.stack([a, b, c])
    assert agent_collision_rate(pos, 0.3) == pytest.approx(2 / 3)
    late = np.stack([a, line([0, -6], [0, 1], 101), c])  # b 1 m behind: closest gap 1/sqrt(2) m at 5.5 s
    assert agent_collision_rate(late, 0.3) == 0.0  # 0.707 > 0.6
    assert agent_collision_rate(late, [0.3, 0.45, 0.3]) == pytest.approx(2 / 3)  # 0.707 < 0.75
    valid = np.ones((3, 101), dtype=bool)
    valid[1, 40:] = False  # b disappears before the crossing
    assert agent_collision_rate(pos, 0.3, valid) == 0.0


def test_obstacle_collision_rate_counts_frames_with_any_point_off():
    wall = np.array([[2.0, -5.0], [3.0, -5.0], [3.0, 5.0], [2.0, 5.0]])
    raster = WorldRaster.from_polygons([wall], None, (-5.0, -5.0, 10.0, 5.0))
    # walks +X at 0.5 m/frame from x = 0: centres 0, 0.5, ..., 4.5; box 0.4 m long reaches x +- 0.2
    pos = np.stack([np.arange(10) * 0.5, np.zeros(10)], axis=1)[None]
    head = np.zeros((1, 10))
    # frames with centre 2.0, 2.5, 3.0 touch the wall (x in [2, 3]); 1.5 + 0.2 and 3.5 - 0.2 do not
    assert obstacle_collision_rate(pos, head, raster, 0.4, 0.4) == pytest.approx(3 / 10)
    still = np.zeros((2, 5, 2))
    assert obstacle_collision_rate(still, np.zeros((2, 5)), raster, 0.4, 0.4) == 0.0


def test_touching_discs_are_not_a_collision_with_the_tolerance():
    a = np.zeros((5, 2))
    b = a + [0.795, 0.0]  # 0.4 m discs 5 mm into each other: touching at the data's precision
    c = a + [0.78, 0.0] + [0.0, 10.0]
    d = c - [0.78, 0.0]  # 2 cm overlap: a collision either way
    pos = np.stack([a, b, c, d])
    assert agent_collision_rate(pos, 0.4) == 1.0  # the old score counts the touching pair
    assert agent_collision_rate(pos, 0.4, tolerance=TOUCH_TOLERANCE) == 0.5


def test_obstacle_disk_rate_measures_the_radius_against_the_polygon():
    box = np.array([[2.0, -1.0], [3.0, -1.0], [3.0, 1.0], [2.0, 1.0]])
    xs = np.array([1.0, 1.595, 1.605, 1.62, 2.5, 3.39, 4.0])  # gaps to the box: 1, .405, .395, .38, inside, .39, 1
    pos = np.stack([xs, np.zeros_like(xs)], axis=1)[None]
    # with the 1 cm tolerance a disk of 0.4 m hits when the gap is under 0.39 m: 1.62 and inside
    assert obstacle_disk_collision_rate(pos, 0.4, [box]) == pytest.approx(2 / 7)
    assert obstacle_disk_collision_rate(pos, 0.4, [box], tolerance=0.0) == pytest.approx(4 / 7)
    assert obstacle_disk_collision_rate(pos, [0.2], [box]) == pytest.approx(1 / 7)  # only inside
    assert obstacle_disk_collision_rate(pos, 0.4, []) == 0.0
    valid = np.zeros((1, 7), dtype=bool)
    valid[0, :2] = True
    assert obstacle_disk_collision_rate(pos, 0.4, [box], valid) == 0.0


def test_orca_maps_ground_truth_has_no_disk_collisions():
    """Scenes 900-919 of `data orca-maps --scenes 1000 --seed 0` (the first fifth of the test split, every frame):
    RVO2 keeps 0.4 m disks apart and off the obstacles, so the paper's scoring gives 0; the old box does not."""
    from trace_pace_addon.data.orca_gen import RADIUS, RASTER_BOUNDS, simulate_scene
    from trace_pace_addon.maps import WorldRaster
    box = disk = agents = 0.0
    count = 0
    for g in range(900, 920):
        s = simulate_scene("maps", np.random.default_rng([0, g]))
        p = s["positions"].astype(np.float32)  # as saved
        obstacles = [o.astype(np.float32) for o in s["obstacles"]]
        disk += obstacle_disk_collision_rate(p, RADIUS, obstacles)
        agents += agent_collision_rate(p, RADIUS, tolerance=TOUCH_TOLERANCE)
        raster = WorldRaster.from_polygons(s["obstacles"], [], RASTER_BOUNDS)
        box += obstacle_collision_rate(p, s["headings"], raster, 2 * RADIUS, 2 * RADIUS)
        count += bool(obstacles)
    assert count >= 15 and disk == 0.0 and agents == 0.0
    assert box > 0.0


def test_waypoint_errors():
    pos = np.stack([line([0, 0], [1, 0]), line([0, 0], [0, 2])])  # 5 m along x; 10 m along y
    targets = np.array([[3.0, 1.0], [0.0, 20.0]])
    np.testing.assert_allclose(waypoint_error(pos, targets), [1.0, 10.0], atol=1e-12)
    mask = np.zeros((2, 51), dtype=bool)
    mask[:, :11] = True  # only the first second: x <= 1 for agent 0
    np.testing.assert_allclose(waypoint_error(pos, targets, mask), [np.hypot(2, 1), 18.0], atol=1e-12)
    np.testing.assert_allclose(waypoint_error_at(pos, targets, 0), [np.hypot(3, 1), 20.0])
    np.testing.assert_allclose(waypoint_error_at(pos, targets, [30, 50]), [1.0, 10.0], atol=1e-12)


def test_constant_speed_has_zero_acceleration_and_zero_emd_to_itself():
    pos = np.stack([line([0, 0], [1.2, 0.0], 81), line([5, 5], [0.0, -0.8], 81)])
    f = realism_features(pos, DT)
    assert len(f["speed"]) == 2 * 16  # 81 frames -> 17 at 0.5 s -> 16 velocities
    np.testing.assert_allclose(np.sort(np.unique(np.round(f["speed"], 9))), [0.8, 1.2])
    for key in ("lon_acc", "lat_acc", "jerk"):
        np.testing.assert_allclose(f[key], 0.0, atol=1e-9)
    emd = realism_emd(pos, pos, DT)
    assert set(emd) == {"speed", "lon_acc", "lat_acc", "jerk"}
    assert all(v == 0.0 for v in emd.values())


def test_speed_shift_gives_known_emd():
    slow = np.stack([line([0, 0], [1.025, 0], 51)])  # speed bin [1.00, 1.05)
    fast = np.stack([line([0, 0], [0, 1.525], 51)])  # speed bin [1.50, 1.55): 10 bins of 0.05 m/s away
    emd = realism_emd(slow, fast, DT)
    assert emd["speed"] == pytest.approx(0.5)
    assert emd["lon_acc"] == pytest.approx(0.0) and emd["jerk"] == pytest.approx(0.0)


def test_emd_and_histogram_by_hand():
    edges = np.arange(5.0)
    assert emd_1d([1, 0, 0, 0], [0, 0, 1, 0], edges) == pytest.approx(2.0)
    assert emd_1d([0.5, 0.5, 0, 0], [0, 0, 0.5, 0.5], edges) == pytest.approx(2.0)
    assert emd_1d([0.5, 0, 0, 0.5], [0, 0.5, 0.5, 0], edges) == pytest.approx(1.0)
    h, e = histogram(np.array([-3.0, 0.1, 0.2, 0.9, 5.0]), (0.0, 1.0), bins=2)  # -3 and 5 dropped
    np.testing.assert_allclose(h, [2 / 3, 1 / 3])
    np.testing.assert_allclose(e, [0.0, 0.5, 1.0])


def test_acceleration_uses_world_heading():
    t = np.arange(51) * DT
    along_x = np.stack([0.5 * 0.4 * t ** 2, np.zeros_like(t)], axis=1)  # 0.4 m/s^2 along +X
    along_y = along_x[:, ::-1] + np.array([0.0, 1.0])  # the same along +Y
    pos = np.stack([along_x, along_y])
    f = realism_features(pos, DT)
    np.testing.assert_allclose(np.sort(f["lon_acc"])[-8:], 0.4, atol=1e-9)  # agent 0: |a| cos 0
    np.testing.assert_allclose(np.sort(f["lon_acc"])[:8], 0.0, atol=1e-9)  # agent 1: |a| cos 90 deg
    np.testing.assert_allclose(f["jerk"], 0.0, atol=1e-9)
    lon, lat = mean_abs_acceleration(pos, DT, per_agent=True)
    np.testing.assert_allclose(lon, [0.4, 0.0], atol=1e-9)
    np.testing.assert_allclose(lat, [0.0, 0.4], atol=1e-9)
    assert mean_abs_acceleration(pos, DT) == pytest.approx((0.2, 0.2))
    # given headings override the velocity direction: facing +Y while accelerating along +X
    lon, lat = mean_abs_acceleration(pos[:1], DT, headings=np.full((1, 51), np.pi / 2))
    assert (lon, lat) == pytest.approx((0.0, 0.4))


def test_jerk_of_a_cubic():
    t = np.arange(51) * DT
    pos = np.stack([0.3 * t ** 3 / 6, np.zeros_like(t)], axis=1)[None]  # jerk 0.3 m/s^3
    np.testing.assert_allclose(realism_features(pos, DT)["jerk"], 0.3, atol=1e-9)
