"""Freehand reconstruction: known answers on synthetic sweeps, and agreement with a plain, loop-by-loop
transcription of PLUS's C++ (vtkPlusPasteSliceIntoVolume / vtkPlusFillHolesInVolume) on small random inputs."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from pipeline.freehand import (
    HoleFillingElement,
    ReconstructionConfig,
    clip_bounds,
    fill_holes,
    image_to_reference_from_sweep,
    output_geometry,
    reconstruct,
    reconstruct_sweep,
)
from pipeline.sweep import Sweep

# ---------------------------------------------------------------------------------------------------------
# A literal transcription of PLUS, one pixel at a time (slow; for a few hundred pixels only)
# ---------------------------------------------------------------------------------------------------------

MAGIC = 103079215104.0


def ref_round_d(x: float) -> int:
    return int(math.floor(x + (MAGIC + 0.5)) - MAGIC)


def ref_floor_d(x: float) -> int:
    return int(math.floor(x + MAGIC) - MAGIC)


def ref_fix(x: float) -> int:
    return int(np.rint(x * 16384.0))


def ref_fmul(a: int, b: int) -> int:
    return (a * b + 8192) >> 14


def ref_reconstruct(frames, mats, cfg: ReconstructionConfig):
    rows, cols = frames.shape[1:]
    x0, x1, y0, y1 = clip_bounds((rows, cols), cfg)
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for m in mats:
        for cx, cy in ((x0, y0), (x0, y1), (x1, y0), (x1, y1)):
            p = [m[i][0] * cx + m[i][1] * cy + m[i][2] * 0 + m[i][3] * 1 for i in range(3)]
            lo = np.minimum(lo, p)
            hi = np.maximum(hi, p)
    sp = cfg.output_spacing_mm
    rounding = {"nearest": lambda x: math.floor(x + 0.5), "truncate": int, "ceil": math.ceil}[cfg.extent_rule]
    dims = [rounding((hi[i] - lo[i]) / sp[i]) + 1 for i in range(3)]
    out = np.zeros(dims[::-1], dtype=np.int64)
    acc = np.zeros(dims[::-1], dtype=np.int64)
    vfr = np.linalg.inv(np.array([[sp[0], 0, 0, lo[0]], [0, sp[1], 0, lo[1]], [0, 0, sp[2], lo[2]], [0, 0, 0, 1]]))
    fixed = cfg.optimization == "FULL"
    for frame, m in zip(frames, mats, strict=True):
        mm = vfr @ m
        fm = [[ref_fix(mm[i][j]) for j in range(4)] for i in range(3)]
        for v in range(y0, y1 + 1):
            for u in range(x0, x1 + 1):
                val = int(frame[v, u])
                if cfg.pixel_rejection_threshold is not None and val < cfg.pixel_rejection_threshold:
                    continue
                if fixed:
                    p = [fm[i][3] + v * fm[i][1] + u * fm[i][0] for i in range(3)]
                    rnd = [(q + 8192) >> 14 for q in p]
                elif cfg.optimization == "PARTIAL":
                    p = [(mm[i][3] + v * mm[i][1]) + u * mm[i][0] for i in range(3)]
                    rnd = [ref_round_d(q) for q in p]
                else:
                    p = [((mm[i][0] * u + mm[i][1] * v) + mm[i][2] * 0.0) + mm[i][3] for i in range(3)]
                    rnd = [ref_round_d(q) for q in p]
                if not all(0 <= rnd[i] < dims[i] for i in range(3)):
                    continue
                if cfg.interpolation == "NEAREST_NEIGHBOR":
                    ix, iy, iz = rnd
                    a = acc[iz, iy, ix]
                    if cfg.compounding == "MEAN":
                        if a <= 65279:
                            newa = a + 256
                            out[iz, iy, ix] = (val * 256 + out[iz, iy, ix] * a) // newa
                            acc[iz, iy, ix] = newa
                        else:
                            out[iz, iy, ix] = int(0.99609375 * val + 0.00390625 * out[iz, iy, ix])
                    elif cfg.compounding == "MAXIMUM":
                        out[iz, iy, ix] = max(out[iz, iy, ix], val)
                        acc[iz, iy, ix] = 256 if cfg.optimization != "NONE" else min(a + 256, 65535)
                    else:
                        out[iz, iy, ix] = val
                        acc[iz, iy, ix] = 256 if cfg.optimization != "NONE" else min(a + 256, 65535)
                    continue
                # trilinear splat
                if fixed:
                    i0 = [q >> 14 for q in p]
                    fr = [q - (i << 14) for q, i in zip(p, i0, strict=True)]
                    one = 16384
                    mul = ref_fmul
                    minw = ref_fix(0.125)
                else:
                    i0 = [ref_floor_d(q) for q in p]
                    fr = [q - i for q, i in zip(p, i0, strict=True)]
                    one = 1.0

                    def mul(a, b):
                        return a * b
                    minw = 0.125
                i1 = [i + (f != 0) for i, f in zip(i0, fr, strict=True)]
                if not all(i0[i] >= 0 and i1[i] <= dims[i] - 1 for i in range(3)):
                    continue
                fx, fy, fz = fr
                rx, ry, rz = (one - f for f in fr)
                fdx = [mul(rx, mul(ry, rz)), mul(rx, mul(ry, fz)), mul(rx, mul(fy, rz)), mul(rx, mul(fy, fz)),
                       mul(fx, mul(ry, rz)), mul(fx, mul(ry, fz)), mul(fx, mul(fy, rz)), mul(fx, mul(fy, fz))]
                for j in range(7, -1, -1):
                    f = fdx[j]
                    if f == 0:
                        continue
                    ix = i1[0] if j & 4 else i0[0]
                    iy = i1[1] if j & 2 else i0[1]
                    iz = i1[2] if j & 1 else i0[2]
                    o = int(out[iz, iy, ix])
                    a_old = int(acc[iz, iy, ix])
                    a = a_old << 14 if fixed else float(a_old)
                    if cfg.compounding in ("MAXIMUM", "LATEST"):
                        if f >= minw and (cfg.compounding == "LATEST" or val > o):
                            out[iz, iy, ix] = val
                            a = f * 256
                    else:
                        if fixed:
                            r = ref_fix(a_old / 256.0)
                            a = f + r
                            q = ref_fix((f * val + r * o) / a)
                            out[iz, iy, ix] = (q + 8192) >> 14
                            a = a * 256
                        else:
                            r = a_old / 256.0
                            a = f + r
                            out[iz, iy, ix] = ref_round_d((f * val + r * o) / a)
                            a = a * 256
                    if fixed:
                        acc[iz, iy, ix] = 65535 if a >= (65535 << 14) else (a + 8192) >> 14
                    else:
                        acc[iz, iy, ix] = 65535 if not a < 65535 else ref_round_d(a)
    return out.astype(np.uint8), acc.astype(np.uint16), lo, tuple(dims)


STICKS = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (1, -1, 0), (1, 0, -1), (0, 1, -1),
          (1, 1, 1), (-1, 1, 1), (1, -1, 1), (-1, -1, 1)]


def ref_sticks(vol, acc, limit, nsticks):
    """vtkPlusFillHolesInVolume::applySticks, voxel by voxel."""
    dz, dy, dx = vol.shape
    out = vol.copy()
    for z in range(dz):
        for y in range(dy):
            for x in range(dx):
                if acc[z, y, x] != 0:
                    continue
                values, weights = [0] * 13, [0.0] * 13
                for i, (sx, sy, sz) in enumerate(STICKS):
                    xt, yt, zt = x, y, z
                    valid = False
                    j = 1
                    while j + 1 <= limit:
                        xt, yt, zt = xt + sx, yt + sy, zt + sz
                        if not (0 <= xt < dx and 0 <= yt < dy and 0 <= zt < dz):
                            break
                        if acc[zt, yt, xt] != 0:
                            fwd, fval, valid = j, int(vol[zt, yt, xt]), True
                            break
                        j += 1
                    if not valid:
                        continue
                    xt, yt, zt = x, y, z
                    valid = False
                    j = 1
                    while j + fwd + 1 <= limit:
                        xt, yt, zt = xt - sx, yt - sy, zt - sz
                        if not (0 <= xt < dx and 0 <= yt < dy and 0 <= zt < dz):
                            break
                        if acc[zt, yt, xt] != 0:
                            rvs, rval, valid = j, int(vol[zt, yt, xt]), True
                            break
                        j += 1
                    if not valid:
                        continue
                    total = float(fwd + rvs + 1)
                    wf = (rvs + 1) / total
                    wr = 1.0 - wf
                    weights[i] = 1.0 / (total * math.sqrt(float(sx * sx + sy * sy + sz * sz)))
                    values[i] = int(wr * rval + wf * fval)
                used, swv, sw = 0, 0.0, 0.0
                while used < nsticks:
                    mw = max(weights)
                    if mw == 0:
                        break
                    for i in range(13):
                        if weights[i] == mw:
                            swv += values[i] * weights[i]
                            sw += weights[i]
                            used += 1
                            weights[i] = 0.0
                out[z, y, x] = int(swv / sw) if sw != 0 else 0
    return out


# ---------------------------------------------------------------------------------------------------------


def random_poses(rng, n, *, spacing=0.3):
    """Pixel-to-reference matrices of a wobbling sweep along y with a sheared calibration."""
    mats = []
    for k in range(n):
        a, b, c = rng.normal(0, 0.25, 3)
        ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
        rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
        ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
        rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
        r = rz @ ry @ rx
        cal = np.array([[spacing, 0.02, 0], [0.01, 0, spacing * 0.9], [0, spacing * 1.1, 0]])
        m = np.eye(4)
        m[:3, :3] = r @ cal
        m[:3, 3] = [rng.normal(3, 0.3), 0.45 * k + rng.normal(0, 0.1), rng.normal(-2, 0.3)]
        mats.append(m)
    return np.array(mats)


CASES = [
    dict(interpolation="NEAREST_NEIGHBOR", compounding="MEAN", optimization="FULL"),
    dict(interpolation="NEAREST_NEIGHBOR", compounding="MAXIMUM", optimization="FULL"),
    dict(interpolation="NEAREST_NEIGHBOR", compounding="LATEST", optimization="FULL"),
    dict(interpolation="LINEAR", compounding="MEAN", optimization="FULL"),
    dict(interpolation="LINEAR", compounding="MAXIMUM", optimization="FULL"),
    dict(interpolation="LINEAR", compounding="LATEST", optimization="FULL"),
    dict(interpolation="NEAREST_NEIGHBOR", compounding="MEAN", optimization="NONE"),
    dict(interpolation="NEAREST_NEIGHBOR", compounding="MAXIMUM", optimization="NONE"),
    dict(interpolation="LINEAR", compounding="MEAN", optimization="PARTIAL"),
    dict(interpolation="LINEAR", compounding="MAXIMUM", optimization="NONE"),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(v[:4] for v in c.values()))
def test_matches_plus_transcription(case):
    rng = np.random.default_rng(7)
    frames = rng.integers(0, 256, (4, 9, 11), dtype=np.uint8)
    frames[:, :2, :3] = 0  # some black pixels (they count for MEAN/LATEST, not for LINEAR MAXIMUM)
    mats = random_poses(rng, 4)
    cfg = ReconstructionConfig(output_spacing_mm=(0.5, 0.45, 0.55), clip_rectangle_origin=(1, 1),
                               clip_rectangle_size=(8, 6), **case)
    res = reconstruct(frames, mats, cfg)
    ref_out, ref_acc, lo, dims = ref_reconstruct(frames, mats, cfg)
    assert res.dimensions == dims
    np.testing.assert_allclose(res.volume.origin_mm, lo, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(res.accumulation, ref_acc)
    np.testing.assert_array_equal(res.volume.data, ref_out)
    assert res.volume.data.any()


def test_many_insertions_into_one_voxel_saturate_as_plus():
    # 300 identical frames squeezed into a 1-voxel-thick grid: NN MEAN passes 255 insertions per voxel.
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (300, 3, 3), dtype=np.uint8)
    m = np.tile(np.diag([1.0, 1.0, 1.0, 1.0]), (300, 1, 1))
    m[:, :3, :3] = [[1, 0, 0], [0, 0, 0.0], [0, 1, 0]]  # image v -> reference z; every frame at y = 0
    cfg = ReconstructionConfig(output_spacing_mm=(1.0, 1.0, 1.0), interpolation="NEAREST_NEIGHBOR",
                               compounding="MEAN")
    res = reconstruct(frames, m, cfg)
    ref_out, ref_acc, _lo, _dims = ref_reconstruct(frames, m, cfg)
    np.testing.assert_array_equal(res.volume.data, ref_out)
    np.testing.assert_array_equal(res.accumulation, ref_acc)
    assert res.accumulation.max() == 65280
    # past 255 insertions PLUS's recursive filter keeps (almost) the latest value
    assert np.abs(res.volume.data[:, 0, :].astype(int) - frames[-1]).max() <= 1
    # below that, its truncating running mean drifts below the exact mean
    few = reconstruct(frames[:200], m[:200], cfg).volume.data[:, 0, :]
    assert few.mean() < frames[:200].mean(axis=0).mean() - 5


def test_axis_aligned_frame_is_copied_exactly():
    # One frame, pixel spacing = voxel spacing, image plane = x-z plane: the volume is the image.
    rng = np.random.default_rng(2)
    img = rng.integers(1, 256, (1, 6, 8), dtype=np.uint8)
    m = np.eye(4)
    m[:3, :3] = [[0.5, 0, 0], [0, 0, 0.5], [0, 0.5, 0]]
    m[:3, 3] = [10.0, -3.0, 2.0]
    for interp in ("NEAREST_NEIGHBOR", "LINEAR"):
        for comp in ("MEAN", "MAXIMUM", "LATEST"):
            cfg = ReconstructionConfig(output_spacing_mm=(0.5, 0.5, 0.5), interpolation=interp, compounding=comp)
            res = reconstruct(img, m[None], cfg)
            assert res.dimensions == (8, 1, 6)
            np.testing.assert_allclose(res.volume.origin_mm, [10.0, -3.0, 2.0])
            np.testing.assert_array_equal(res.volume.data[:, 0, :], img[0])


def test_output_geometry_known_answer():
    # Two frames 0..10 px (11 columns), spacing 1 mm, translated by 5 mm along y; clip 2..7 columns.
    m0 = np.eye(4)
    m1 = np.eye(4)
    m1[1, 3] = 5.0
    cfg = ReconstructionConfig(output_spacing_mm=(0.5, 2.0, 1.0), clip_rectangle_origin=(2, 1),
                               clip_rectangle_size=(5, 3))
    origin, dims = output_geometry(np.stack([m0, m1]), (6, 11), cfg)
    # PLUS includes column origin+size (7) and row 1+3 = 4: x 2..7, y 1..4 (+5), z 0
    np.testing.assert_allclose(origin, [2.0, 1.0, 0.0])
    assert dims == (11, 5, 1)


def test_skip_interval_and_invalid_frames():
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 256, (5, 4, 5), dtype=np.uint8)
    mats = random_poses(rng, 5)
    mats[1] = np.nan
    cfg = ReconstructionConfig(output_spacing_mm=(0.6, 0.6, 0.6), skip_interval=2)
    sweep = Sweep(frames=frames, times_s=np.arange(5.0), base_from_probe=np.tile(np.eye(4), (5, 1, 1)),
                  mm_per_row=0.3, mm_per_col=0.3, meta={"image_to_reference": mats,
                                                         "plus_frame_index": np.arange(5)})
    res = reconstruct_sweep(sweep, cfg)
    assert res.frames_inserted == 3  # frames 0, 2, 4
    ok = np.array([True, False, True, True, True])
    direct = reconstruct(frames[[0, 2, 4]], mats[[0, 2, 4]], cfg)
    # the grid comes from all valid frames (including frame 3), so it may differ from the 3-frame one
    _origin, dims = output_geometry(mats[ok], (4, 5), cfg)
    assert res.dimensions == dims
    assert direct.frames_inserted == 3


@pytest.mark.parametrize("cols", [9, 8])  # odd: the middle column is a pixel; even: it falls between two
def test_sweep_convention_matches_pixel_positions(cols):
    """A sweep's ImageToReference puts pixel (u, v) where the Sweep convention does, for a pose turned every
    way (not the identity): x_E = (u - (cols - 1) / 2) * mm_per_col, z_E = v * mm_per_row; its unused image
    axis runs along y_E so that it stays invertible, as PLUS needs."""
    rng = np.random.default_rng(4)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pose = np.eye(4)
    pose[:3, :3] = q * np.sign(np.linalg.det(q))  # a proper rotation: det +1
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    assert np.degrees(np.arccos((np.trace(pose[:3, :3]) - 1) / 2)) > 30  # really turned
    pose[:3, 3] = [1, 2, 3]
    frames = np.zeros((1, 7, cols), dtype=np.uint8)
    sweep = Sweep(frames=frames, times_s=[0.0], base_from_probe=pose[None], mm_per_row=0.2, mm_per_col=0.3)
    m = image_to_reference_from_sweep(sweep)[0]
    middle = (cols - 1) / 2
    for row, col in ((0, 0), (6, cols - 1), (3, 4), (5, middle)):
        xe, ze = (col - middle) * 0.3, row * 0.2
        np.testing.assert_allclose(m @ [col, row, 0, 1], pose @ [xe, 0, ze, 1], atol=1e-12)
    np.testing.assert_allclose(m @ [middle, 0, 0, 1], pose[:, 3], atol=1e-12)  # the middle of the face: E's origin
    np.testing.assert_allclose(m[:3, 2], 0.3 * pose[:3, 1], atol=1e-12)
    assert abs(np.linalg.det(m)) == pytest.approx(0.3 * 0.3 * 0.2)


def test_stick_hole_filling_matches_plus_transcription():
    rng = np.random.default_rng(5)
    vol = rng.integers(0, 256, (7, 8, 9), dtype=np.uint8)
    acc = (rng.random((7, 8, 9)) < 0.25).astype(np.uint16) * 256
    vol[acc == 0] = 0
    for limit, k in ((9, 1), (4, 1), (6, 3)):
        el = HoleFillingElement(type="STICK", stick_length_limit=limit, number_of_sticks_to_use=k)
        got, n = fill_holes(vol, acc, (el,))
        want = ref_sticks(vol, acc, limit, k)
        np.testing.assert_array_equal(got, want)
        assert n > 0


def test_kernel_hole_filling_fills_a_gap_with_the_neighbours_mean():
    vol = np.zeros((5, 5, 5), dtype=np.uint8)
    acc = np.zeros((5, 5, 5), dtype=np.uint16)
    vol[:, :, [1, 3]] = 100
    acc[:, :, [1, 3]] = 256
    for el in (HoleFillingElement(type="GAUSSIAN", size=3, stdev=1.0, min_ratio=0.1),
               HoleFillingElement(type="DISTANCE_WEIGHT_INVERSE", size=3, min_ratio=0.1),
               HoleFillingElement(type="NEAREST_NEIGHBOR", size=3, min_ratio=0.1),
               HoleFillingElement(type="GAUSSIAN_ACCUMULATION", size=3, stdev=1.0, min_ratio=0.1)):
        got, n = fill_holes(vol, acc, (el,))
        assert np.all(got[1:4, 1:4, 2] >= 99), el.type  # the gap between the two filled planes
        assert n > 0
    # a minimum ratio that cannot be met fills nothing
    got, n = fill_holes(vol, acc, (HoleFillingElement(type="GAUSSIAN", size=3, stdev=1.0, min_ratio=0.99),))
    assert n == 0 and not got[:, :, 2].any()


def test_fan_clipping_limits_the_pasted_pixels():
    frames = np.full((1, 40, 41), 200, dtype=np.uint8)
    m = np.eye(4)
    m[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, 1, 0]]
    base = ReconstructionConfig(output_spacing_mm=(1.0, 1.0, 1.0), interpolation="NEAREST_NEIGHBOR")
    fan = replace(base, fan_angles_deg=(-30.0, 30.0), fan_origin_pixel=(20.0, 0.0), fan_radius_start_pixel=5.0,
                  fan_radius_stop_pixel=35.0)
    full = reconstruct(frames, m[None], base).volume.data[:, 0, :]
    clipped = reconstruct(frames, m[None], fan).volume.data[:, 0, :]
    assert full.all()
    assert 0 < clipped.astype(bool).sum() < full.size / 2
    assert not clipped[2, 20] and clipped[20, 20]  # inside the start radius: skipped; in the fan: pasted
    assert not clipped[30, 0] and not clipped[39, 20]  # outside the angle; beyond the stop radius
    for opt in ("PARTIAL", "NONE"):
        other = reconstruct(frames, m[None], replace(fan, optimization=opt)).volume.data[:, 0, :]
        assert abs(int(other.astype(bool).sum()) - int(clipped.astype(bool).sum())) < 0.15 * clipped.astype(bool).sum()


@pytest.mark.parametrize("bad", [
    dict(output_spacing_mm=(0.0, 1.0, 1.0)), dict(interpolation="CUBIC"), dict(optimization="SOME"),
    dict(compounding="IMPORTANCE_MASK"), dict(compounding="MEDIAN"), dict(skip_interval=0),
])
def test_bad_configurations_raise(bad):
    with pytest.raises(ValueError):
        ReconstructionConfig(**bad)


def test_bad_inputs_raise():
    cfg = ReconstructionConfig()
    with pytest.raises(ValueError, match="uint8"):
        reconstruct(np.zeros((1, 3, 3), np.float32), np.eye(4)[None], cfg)
    with pytest.raises(ValueError, match="no frame"):
        reconstruct(np.zeros((1, 3, 3), np.uint8), np.full((1, 4, 4), np.nan), cfg)
    with pytest.raises(ValueError, match="clip rectangle"):
        reconstruct(np.zeros((1, 3, 3), np.uint8), np.eye(4)[None],
                    replace(cfg, clip_rectangle_origin=(10, 10), clip_rectangle_size=(2, 2)))


def numpy_reconstruct(frames, mats, cfg):
    """The vectorised numpy formulation (events in PLUS's order, then the compounder), without the compiled
    LINEAR MEAN loop: out and acc (z, y, x)."""
    from pipeline.freehand_compound import Compounder
    from pipeline.freehand_paste import Paster

    origin, dims = output_geometry(mats, frames.shape[1:], cfg)
    paster = Paster(frames.shape[1:], origin, dims, cfg)
    comp = Compounder(dims[0] * dims[1] * dims[2], cfg)
    for frame, m in zip(frames, mats, strict=True):
        comp.add(paster.events(frame, m))
    shape = (dims[2], dims[1], dims[0])
    return comp.out.reshape(shape), comp.acc.reshape(shape)


@pytest.mark.parametrize("optimization", ["FULL", "PARTIAL", "NONE"])
def test_linear_mean_matches_transcription_on_dark_frames(optimization):
    # Mostly dark frames, several passes over the same voxels: insertions of the value a voxel holds (which
    # the compiled loop leaves as they are, computing only the accumulation) among ones that change it.
    rng = np.random.default_rng(11)
    frames = rng.integers(0, 256, (12, 9, 11), dtype=np.uint8)
    frames[frames < 170] = 0
    frames[3] = 0
    mats = random_poses(rng, 12)
    mats[6:] = mats[:6]  # a second pass over the same voxels: non-empty voxels meet dark pixels
    cfg = ReconstructionConfig(output_spacing_mm=(0.5, 0.45, 0.55), interpolation="LINEAR", compounding="MEAN",
                               optimization=optimization)
    ref_out, ref_acc, _lo, _dims = ref_reconstruct(frames, mats, cfg)
    res = reconstruct(frames, mats, cfg)
    np.testing.assert_array_equal(res.accumulation, ref_acc)
    np.testing.assert_array_equal(res.volume.data, ref_out)
    assert ref_out.any() and (ref_acc[ref_out == 0] > 0).any()


@pytest.mark.parametrize("optimization", ["FULL", "PARTIAL", "NONE"])
def test_compiled_linear_mean_is_the_transcription_and_the_numpy_path(optimization):
    # The compiled LINEAR MEAN loop (pipeline.freehand_mean) against the loop-by-loop transcription of PLUS and
    # against the numpy formulation, on an input shaped like PLUS's frames: 0.1 mm pixels into 0.5 mm voxels
    # (runs of pixels that share their first corner), a dark band and a uniform patch, a frame revisiting filled
    # voxels, and an axis-aligned pair of frames on voxel planes (fractions exactly 0: zero-weight corners, some
    # past the grid's last voxel).
    rng = np.random.default_rng(23)
    frames = rng.integers(0, 256, (5, 14, 16), dtype=np.uint8)
    frames[:, :, :6] = 0
    frames[1, 4:9, 8:12] = 90
    mats = random_poses(rng, 5, spacing=0.1)
    mats[4] = mats[1]
    cfg = ReconstructionConfig(output_spacing_mm=(0.5, 0.5, 0.5), interpolation="LINEAR", compounding="MEAN",
                               optimization=optimization)
    aligned = np.tile(np.eye(4), (2, 1, 1))
    aligned[:, :3, :3] = [[0.25, 0, 0], [0, 0, 0.0], [0, 0.25, 0]]  # u -> x, v -> z, 2 pixels per voxel
    aligned[1, 1, 3] = 0.5  # the second frame one voxel further along y: on the grid's last plane
    for fr, ms in ((frames, mats), (frames[:2, :9, :12], aligned)):
        ref_out, ref_acc, _lo, _dims = ref_reconstruct(fr, ms, cfg)
        fast = reconstruct(fr, ms, cfg)
        np.testing.assert_array_equal(fast.accumulation, ref_acc)
        np.testing.assert_array_equal(fast.volume.data, ref_out)
        plain_out, plain_acc = numpy_reconstruct(fr, ms, cfg)
        np.testing.assert_array_equal(fast.accumulation, plain_acc)
        np.testing.assert_array_equal(fast.volume.data, plain_out)
        assert ref_out.any() and (ref_acc[ref_out == 0] > 0).any()


@pytest.mark.parametrize("optimization", ["FULL", "PARTIAL", "NONE"])
def test_compiled_linear_mean_selects_pixels_as_the_numpy_path(optimization):
    # Clip rectangle, fan (start and stop radius), rejection threshold, and a grid smaller than the frames'
    # reach (pixels whose rounded position or trilinear corners fall outside are skipped): the compiled loop
    # pastes exactly the pixels the numpy events do.
    from pipeline.freehand_compound import Compounder
    from pipeline.freehand_paste import Paster

    rng = np.random.default_rng(31)
    frames = rng.integers(0, 256, (3, 30, 34), dtype=np.uint8)
    mats = random_poses(rng, 3, spacing=0.2)
    cfg = ReconstructionConfig(output_spacing_mm=(0.4, 0.4, 0.4), interpolation="LINEAR", compounding="MEAN",
                               optimization=optimization, clip_rectangle_origin=(2, 1), clip_rectangle_size=(29, 26),
                               fan_angles_deg=(-35.0, 30.0), fan_origin_pixel=(17.0, -2.0),
                               fan_radius_start_pixel=6.0, fan_radius_stop_pixel=27.0, pixel_rejection_threshold=40)
    origin, dims = output_geometry(mats, frames.shape[1:], cfg)
    # the grid starts 1 mm in and ends 1 mm early along x and z: frames cross its faces
    origin = origin + np.array([1.0, 0.0, 1.0])
    dims = (dims[0] - 5, dims[1], dims[2] - 5)
    paster = Paster(frames.shape[1:], origin, dims, cfg)
    plain = Compounder(dims[0] * dims[1] * dims[2], cfg)
    out = np.zeros(dims[0] * dims[1] * dims[2], dtype=np.uint8)
    acc = np.zeros_like(out, dtype=np.uint16)
    inserted = 0
    for frame, m in zip(frames, mats, strict=True):
        ev = paster.events(frame, m)
        plain.add(ev)
        inserted += paster.paste_linear_mean(frame, m, out, acc)
        assert int(np.count_nonzero(ev.weights)) > 0
    np.testing.assert_array_equal(acc, plain.acc)
    np.testing.assert_array_equal(out, plain.out)
    assert 0 < np.count_nonzero(acc) < acc.size and inserted > 0
