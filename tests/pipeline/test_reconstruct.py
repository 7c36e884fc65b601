"""Stacking frames into a voxel volume by probe pose: placement, geometry, gaps, incremental updates."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from pipeline.reconstruct import StackReconstructor, stack_sweep

ROWS, COLS = 40, 30
MM_R, MM_C = 0.1, 0.2


def pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, rot_y_deg: float = 0.0) -> np.ndarray:
    p = np.eye(4)
    a = np.radians(rot_y_deg)
    p[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    p[:3, 3] = (x, y, z)
    return p


def frame_with_dot(r: int, c: int, value: int = 200) -> np.ndarray:
    f = np.zeros((ROWS, COLS), dtype=np.uint8)
    f[r, c] = value
    return f


def pixel_in_base(p: np.ndarray, r: float, c: float) -> np.ndarray:
    xe = (c - (COLS - 1) / 2.0) * MM_C
    return (p @ np.array([xe, 0.0, r * MM_R, 1.0]))[:3]


def test_frames_land_where_their_pixels_are() -> None:
    poses = [pose(y=0.5 * k, x=0.4 * k, z=-0.3 * k) for k in range(5)]  # lateral and depth motion too
    frames = [frame_with_dot(20, 10 + k) for k in range(5)]
    rec = StackReconstructor.for_poses(np.stack(poses), image_shape=(ROWS, COLS), mm_per_row=MM_R, mm_per_col=MM_C)
    assert rec.slice_mm == pytest.approx(0.5)
    for f, p in zip(frames, poses, strict=True):
        up = rec.add(f, p)
        assert up.stored
    vol = rec.volume()
    assert vol.data.shape == (rec.grid_rows, 5, rec.grid_cols) and vol.filled.all()
    assert vol.spacing_mm == (MM_C, 0.5, MM_R)
    for k in range(5):
        i, j = np.unravel_index(np.argmax(vol.data[:, k, :]), vol.data[:, k, :].shape)
        assert vol.data[i, k, j] == 200
        assert np.allclose(vol.voxel_to_base(np.array([[i, k, j]]))[0], pixel_in_base(poses[k], 20, 10 + k),
                           atol=1e-9)


def test_in_plane_rotation_is_applied() -> None:
    p0, p1 = pose(), pose(y=0.5, rot_y_deg=10.0)
    rec = StackReconstructor.for_poses(np.stack([p0, p1]), image_shape=(ROWS, COLS), mm_per_row=MM_R,
                                       mm_per_col=MM_C)
    rec.add(frame_with_dot(5, 5), p0)
    rec.add(frame_with_dot(30, 25), p1)
    vol = rec.volume()
    i, j = np.unravel_index(np.argmax(vol.data[:, 1, :]), vol.data[:, 1, :].shape)
    assert np.linalg.norm(vol.voxel_to_base(np.array([[i, 1, j]]))[0] - pixel_in_base(p1, 30, 25)) < 0.15


def test_gaps_are_interpolated_and_closest_frame_wins() -> None:
    rec = StackReconstructor(image_shape=(ROWS, COLS), mm_per_row=MM_R, mm_per_col=MM_C,
                             reference_base_from_probe=pose(), slice_mm=0.2, max_gap_mm=0.5)
    a = np.full((ROWS, COLS), 100, np.uint8)
    b = np.full((ROWS, COLS), 200, np.uint8)
    rec.add(a, pose(y=0.0), labels=np.ones((ROWS, COLS), np.uint8))
    rec.add(b, pose(y=0.6), labels=np.full((ROWS, COLS), 2, np.uint8))
    far = rec.add(np.zeros((ROWS, COLS), np.uint8), pose(y=0.09))  # slice 0 already holds a closer frame
    assert far.slice_index == 0 and not far.stored
    vol, lab = rec.volume(), rec.label_volume()
    assert vol.data.shape[1] == 4 and vol.filled.tolist() == [True, False, False, True]
    inside = rec.grid_rows // 2, rec.grid_cols // 2
    assert vol.data[inside[0], :, inside[1]].tolist() == [100, 133, 167, 200]
    assert lab.data[inside[0], :, inside[1]].tolist() == [1, 1, 2, 2]
    assert np.array_equal(vol.base_from_volume[:3, :3], np.eye(3))


def test_slice_indices_can_go_negative_and_updates_report_them() -> None:
    rec = StackReconstructor(image_shape=(ROWS, COLS), mm_per_row=MM_R, mm_per_col=MM_C,
                             reference_base_from_probe=pose(), slice_mm=0.25)
    ups = [rec.add(frame_with_dot(10, 10), pose(y=y)) for y in (0.0, -0.25, -0.5)]
    assert [u.slice_index for u in ups] == [0, -1, -2]
    assert ups[0].image.shape == rec.grid_shape
    vol = rec.volume()
    assert vol.data.shape[1] == 3
    assert vol.origin_mm[1] == pytest.approx(-0.5)


@pytest.mark.expect_log(r"is clipped", r"tilted out of plane")
def test_stack_sweep_and_warnings(caplog: pytest.LogCaptureFixture) -> None:
    frames = np.stack([frame_with_dot(10, 10) for _ in range(4)])
    poses = np.stack([pose(y=0.3 * k) for k in range(4)])
    vol, lab = stack_sweep(frames, poses, mm_per_row=MM_R, mm_per_col=MM_C, labels=frames // 200)
    assert lab is not None and lab.data.max() == 1 and vol.data.max() == 200
    rec = StackReconstructor(image_shape=(ROWS, COLS), mm_per_row=MM_R, mm_per_col=MM_C,
                             reference_base_from_probe=pose(), slice_mm=0.1, margin_mm=0.0)
    with caplog.at_level(logging.WARNING, logger="pipeline.reconstruct"):
        rec.add(frames[0], pose(x=2.0))
        rec.add(frames[0], pose(y=0.1, rot_y_deg=0.0) @ np.array([[1, 0, 0, 0], [0, 0.9950042, -0.0998334, 0],
                                                                   [0, 0.0998334, 0.9950042, 0], [0, 0, 0, 1]]))
    text = caplog.text
    assert "clipped" in text and "tilted" in text


def test_bad_input_raises() -> None:
    rec = StackReconstructor(image_shape=(ROWS, COLS), mm_per_row=MM_R, mm_per_col=MM_C,
                             reference_base_from_probe=pose(), slice_mm=0.2)
    with pytest.raises(ValueError, match="no frames"):
        rec.volume()
    with pytest.raises(ValueError, match="uint8"):
        rec.add(np.zeros((ROWS, COLS)), pose())
    rec.add(np.zeros((ROWS, COLS), np.uint8), pose())
    with pytest.raises(ValueError, match="no labels"):
        rec.label_volume()
    with pytest.raises(ValueError, match="> 0 mm"):
        StackReconstructor(image_shape=(ROWS, COLS), mm_per_row=MM_R, mm_per_col=MM_C,
                           reference_base_from_probe=pose(), slice_mm=0.0)
    with pytest.raises(ValueError, match="poses"):
        stack_sweep(np.zeros((2, ROWS, COLS), np.uint8), np.stack([pose()]), mm_per_row=MM_R, mm_per_col=MM_C)


def test_the_stack_volume_as_a_file_image_keeps_its_geometry() -> None:
    """``StackVolume.as_image`` (what analyze writes as .mha / .nrrd) puts every voxel where the stack does."""
    from pipeline.volumes import Volume

    poses = [pose(y=0.5 * k, x=0.4 * k, rot_y_deg=10.0) for k in range(5)]
    rec = StackReconstructor.for_poses(np.stack(poses), image_shape=(ROWS, COLS), mm_per_row=MM_R, mm_per_col=MM_C)
    for k, p in enumerate(poses):
        rec.add(frame_with_dot(20, 10 + k), p)
    vol = rec.volume()
    img = vol.as_image()
    assert isinstance(img, Volume) and np.array_equal(img.data, vol.data)
    ijk = np.array([[0, 0, 0], [3, 2, 7], [ROWS - 1, 4, 5]])  # (row, slice, col)
    world = (img.index_to_world() @ np.c_[ijk[:, ::-1], np.ones(len(ijk))].T).T[:, :3]  # files index (i, j, k)
    assert np.allclose(world, vol.voxel_to_base(ijk), atol=1e-9)


def test_a_sweep_known_in_advance_goes_straight_into_the_volume() -> None:
    """for_poses reserves the sweep's slices: the same volumes as slice by slice, take_volumes included, and
    a frame outside them still lands (the reconstructor falls back to one array per slice)."""
    from pipeline.reconstruct import StackReconstructor

    rng = np.random.default_rng(5)
    n, shape = 12, (30, 40)
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    poses[:, 1, 3] = np.sort(rng.uniform(0.0, 3.0, n))  # along the scan, with gaps and repeats
    poses[:, 0, 3] = rng.uniform(-0.5, 0.5, n)
    frames = rng.integers(0, 255, size=(n, *shape), dtype=np.uint8)
    labels = (frames > 200).astype(np.uint8)

    def build(reserve: bool) -> StackReconstructor:
        rec = StackReconstructor.for_poses(poses, image_shape=shape, mm_per_row=0.1, mm_per_col=0.1,
                                           slice_mm=0.2, max_gap_mm=0.6)
        if not reserve:
            rec._unreserve()
        for i in range(n):
            rec.add(frames[i], poses[i], labels=labels[i])
        return rec

    ref = build(False)
    vol, lab = ref.volume(), ref.label_volume()
    res = build(True)
    assert res._reserved is not None
    for a, b in ((res.volume(), vol), (res.label_volume(), lab)):
        assert np.array_equal(a.data, b.data) and np.array_equal(a.filled, b.filled)
        assert np.allclose(a.base_from_volume, b.base_from_volume)
    v2, l2 = res.take_volumes()
    assert l2 is not None and np.array_equal(v2.data, vol.data) and np.array_equal(l2.data, lab.data)
    assert len(res) == 0
    again = build(True)
    far = poses[0].copy()
    far[1, 3] = 5.0  # beyond the reserved slices
    again.add(frames[0], far, labels=labels[0])
    assert again._reserved is None and again.volume().data.shape[1] > vol.data.shape[1]
