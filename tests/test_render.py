"""Camera rendering: geometry against the rig's projection, occlusion, near plane, determinism, looks."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from coperc.config import load_scenario
from coperc.geometry import invert, pose_matrix
from coperc.sim.camera import CameraRig
from coperc.sim.render import Renderer
from coperc.sim.world import Appearance, VehicleState, World

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = load_scenario(ROOT / "scenarios" / "intersection.yaml")
CAV, TARGET = 1000, 1001


@pytest.fixture(scope="module")
def frames():
    world = World(SCENARIO)
    out = list(world.frames(31))
    world.close()
    return out


@pytest.fixture(scope="module")
def rig():
    return CameraRig.from_config(SCENARIO.cameras)


def _renderer(rig):
    return Renderer(rig, SCENARIO.cameras.max_distance, SCENARIO.seed)


def _scene(frame, cav_pose, target=None, occluders=(), lighting="day"):
    """`frame` with only our CAV (at world (x, y, yaw)) and optionally one target vehicle."""
    cav = VehicleState(*cav_pose, length=4.5, width=1.8, height=1.5, vehicle_id=CAV)
    vehicles = (cav,) if target is None else (cav, dataclasses.replace(target, vehicle_id=TARGET))
    return dataclasses.replace(frame, vehicles=vehicles, cav_ids=(CAV,), occluders=tuple(occluders),
                               appearance=Appearance(lighting, 0.0))


def _place(cav_pose, x, y, yaw, length, width, height):
    """A target vehicle at vehicle-frame (x, y, yaw) of a CAV at world `cav_pose`."""
    centre = pose_matrix(*cav_pose) @ np.array([x, y, 0.0, 1.0])
    return VehicleState(centre[0], centre[1], cav_pose[2] + yaw, length, width, height)


def _box_corners_vehicle(cav_pose, box):
    """(8, 3) vehicle-frame corners of an upright box given in the world."""
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    local = np.array([[sx * box.length / 2, sy * box.width / 2, z]
                      for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, box.height)])
    world = local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + (box.x, box.y, 0.0)
    homog = np.c_[world, np.ones(8)]
    return (invert(pose_matrix(*cav_pose)) @ homog.T).T[:, :3]


def _brute_force_mask(rig, cav_pose, box):
    """(Ncam, H, W) bool: pixel centre rays (float64) that meet the box in front of the camera."""
    world_to_box = invert(pose_matrix(box.x, box.y, box.yaw)) @ pose_matrix(*cav_pose)
    half = np.array([box.length / 2, box.width / 2, box.height / 2])
    out = np.zeros((rig.count, rig.height, rig.width), dtype=bool)
    for cam in range(rig.count):
        cam_to_box = world_to_box @ rig.cam_to_vehicle[cam]
        d = rig.pixel_rays()[cam] @ cam_to_box[:3, :3].T          # rays scaled to camera z = 1
        o = cam_to_box[:3, 3] - (0.0, 0.0, box.height / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (-half - o) / d, (half - o) / d
        enter = np.nanmax(np.minimum(t0, t1), axis=-1)
        leave = np.nanmin(np.maximum(t0, t1), axis=-1)
        out[cam] = (enter <= leave) & (enter > 0.05)
    return out


def test_projected_points_land_on_the_vehicle_the_renderer_draws(frames, rig):
    cav_pose = (12.0, -7.0, 0.7)
    # A body-only box (lower than a cabin) so that its silhouette is exactly its 8 corners' hull.
    target = _place(cav_pose, 9.0, 1.5, 0.4, 4.0, 1.8, 0.9)
    views = _renderer(rig).render(_scene(frames[0], cav_pose, target), CAV)
    ids = views.vehicle_ids[0]                                    # the front camera
    assert set(np.unique(views.vehicle_ids)) <= {-1, TARGET}

    # The centre of the box and points just inside each corner project onto target pixels.
    corners = _box_corners_vehicle(cav_pose, target)
    centre = corners.mean(axis=0)
    inner = centre + 0.85 * (corners - centre)
    pixels, depth = rig.project(np.vstack([centre, inner]))
    assert np.all(depth[0] > 0)
    for u, v in pixels[0]:
        assert ids[int(v), int(u)] == TARGET, (u, v)

    # The drawn silhouette's bounding rectangle is the projected corners' to within a pixel.
    corner_px, _ = rig.project(corners)
    rows, cols = np.nonzero(ids == TARGET)
    assert abs(cols.min() + 0.5 - corner_px[0, :, 0].min()) <= 1.0
    assert abs(cols.max() + 0.5 - corner_px[0, :, 0].max()) <= 1.0
    assert abs(rows.min() + 0.5 - corner_px[0, :, 1].min()) <= 1.0
    assert abs(rows.max() + 0.5 - corner_px[0, :, 1].max()) <= 1.0

    # And pixel for pixel it is an independent float64 ray-box test, bar a few edge pixels.
    reference = _brute_force_mask(rig, cav_pose, target)
    assert reference[0].sum() > 100
    assert np.sum((views.vehicle_ids == TARGET) != reference) <= 4


def test_building_hides_the_vehicle_behind_it(frames, rig):
    occluders = frames[0].occluders
    building = min(occluders, key=lambda o: np.hypot(o.x - 30, o.y - 30))   # spans x, y in [15, 45]
    assert abs(building.x - 30) < 1e-6 and abs(building.y - 30) < 1e-6
    cav_pose = (30.0, 5.0, np.pi / 2)                             # looking along +y, at the building
    target = _place(cav_pose, 48.0, 0.0, np.pi / 2, 8.0, 2.5, 3.0)  # at y = 53, behind it
    renderer = _renderer(rig)
    open_view = renderer.render(_scene(frames[0], cav_pose, target), CAV)
    assert np.sum(open_view.vehicle_ids[0] == TARGET) >= 10
    hidden = renderer.render(_scene(frames[0], cav_pose, target, occluders), CAV)
    assert not np.any(hidden.vehicle_ids == TARGET)
    # The building itself is drawn where the vehicle was: not sky, and not the vehicle's colour.
    rows, cols = np.nonzero(open_view.vehicle_ids[0] == TARGET)
    assert not np.array_equal(hidden.images[0, rows, cols], open_view.images[0, rows, cols])


def test_box_partly_behind_the_camera_renders_only_in_front(frames, rig):
    cav_pose = (-20.0, 3.0, 0.0)
    # Beside the CAV, from 4 m behind the front camera (x = 1) to 6 m ahead of it.
    target = _place(cav_pose, 2.0, 3.0, 0.0, 10.0, 2.0, 0.9)
    views = _renderer(rig).render(_scene(frames[0], cav_pose, target), CAV)
    mask = views.vehicle_ids == TARGET
    reference = _brute_force_mask(rig, cav_pose, target)
    assert mask[0].sum() > 100 and reference[0].sum() > 100
    assert np.sum(mask != reference) <= 4
    # Nothing of it appears where the rays would meet it behind the camera.
    _, depth = rig.project(_box_corners_vehicle(cav_pose, target))
    assert depth[0].min() < 0 < depth[0].max()

    # A box wholly behind the front camera (and beside the others' views) is absent from it.
    behind = _place(cav_pose, -6.0, 0.0, 0.0, 3.0, 1.8, 0.9)
    views = _renderer(rig).render(_scene(frames[0], cav_pose, behind), CAV)
    assert not np.any(views.vehicle_ids[0] == TARGET)
    assert np.any(views.vehicle_ids[3] == TARGET)                 # the back camera sees it


def test_rendering_is_a_pure_function_of_the_frame(frames, rig):
    frame = frames[16]
    cav = frame.cav_ids[0]
    fresh = _renderer(rig)
    first = fresh.render(frame, cav)
    again = fresh.render(frame, cav)
    assert np.array_equal(first.images, again.images)
    assert np.array_equal(first.vehicle_ids, again.vehicle_ids)

    # Another renderer that has drawn every CAV along the whole drive first (so its ground
    # windows were built from other places, in another order) draws the same picture.
    travelled = _renderer(rig)
    for other in frames[30::-3]:
        for c in other.cav_ids:
            travelled.render(other, c)
    later = travelled.render(frame, cav)
    assert np.array_equal(first.images, later.images)
    assert np.array_equal(first.vehicle_ids, later.vehicle_ids)


def test_day_is_brighter_than_dusk_brighter_than_night(frames, rig):
    frame = frames[10]
    cav = frame.cav_ids[0]
    renderer = _renderer(rig)
    mean = {look: renderer.render(dataclasses.replace(frame, appearance=Appearance(look, 0.0)), cav)
            .images.mean() for look in ("day", "dusk", "night")}
    assert mean["day"] > mean["dusk"] > mean["night"]
    assert mean["night"] < 0.5 * mean["day"]
