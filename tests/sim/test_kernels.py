"""device.sim.kernels: the compiled lattice sample and table lookups against their definitions in numpy."""

from __future__ import annotations

import numpy as np
import pytest

from device.sim import bmode, kernels
from device.sim.anatomy import SubjectParams

F32 = np.float32


def trilinear_reference(x, y, z, offset, spacing, lattice):  # type: ignore[no-untyped-def]
    """The definition, in float64: the eight nodes around each point of the periodic (x, y, z) lattice, weighted
    trilinearly, divided by the root of the weights' energy."""
    re, im = lattice
    n = np.array(re.shape)
    axes = zip((x, y, z), offset, spacing, strict=True)
    f = np.stack([(np.asarray(a, dtype=np.float64) + o) / s for a, o, s in axes])
    i0 = np.floor(f).astype(np.int64)
    w = f - i0
    acc_re = np.zeros(np.shape(x))
    acc_im = np.zeros(np.shape(x))
    for corner in np.ndindex(2, 2, 2):
        c = np.array(corner)[:, None]
        idx = tuple((i0.reshape(3, -1) + c) % n[:, None])
        weight = np.prod(np.where(c == 1, w.reshape(3, -1), 1 - w.reshape(3, -1)), axis=0).reshape(np.shape(x))
        acc_re += weight * re[idx].reshape(np.shape(x))
        acc_im += weight * im[idx].reshape(np.shape(x))
    energy = np.prod((1 - w) ** 2 + w**2, axis=0)
    return acc_re / np.sqrt(energy), acc_im / np.sqrt(energy)


@pytest.mark.parametrize("tilt", [0.0, 0.05])
def test_lattice_sample_is_the_trilinear_definition(tilt: float) -> None:
    rng = np.random.default_rng(4)
    lattice = (rng.standard_normal((7, 5, 6)).astype(F32), rng.standard_normal((7, 5, 6)).astype(F32))
    planes = np.empty((5, 6, 7, 2), dtype=F32)  # (y, z, x, re/im), as bmode._lattice_planes lays it out
    planes[..., 0] = lattice[0].transpose(1, 2, 0)
    planes[..., 1] = lattice[1].transpose(1, 2, 0)
    spacing = (0.24, 0.30, 0.12)
    # A plane crossing several lattice planes (tilted out of plane), over more than one period, negative too.
    x, z = np.meshgrid(np.linspace(-3.0, 2.5, 23), np.linspace(-0.4, 1.1, 17))
    y = -0.7 + tilt * z * 20 + 0.03 * x
    got = kernels.sample_lattice(x.astype(F32), y.astype(F32), z.astype(F32), (0.5, 1.25, 2.0), spacing, planes)
    want = trilinear_reference(x, y, z, (0.5, 1.25, 2.0), spacing, lattice)
    for g, w in zip(got, want, strict=True):
        assert g.shape == x.shape and g.dtype == F32
        np.testing.assert_allclose(g, w, atol=2e-5)


def test_lattice_sample_takes_one_dimensional_points() -> None:
    x = np.linspace(0.0, 5.0, 11, dtype=F32)
    re, im = bmode.sample_scatterers(x, np.zeros_like(x), np.full_like(x, 3.0), (0.0, 0.0, 0.0))
    re2, im2 = bmode.sample_scatterers(x[None, :], np.zeros((1, 11), F32), np.full((1, 11), 3.0, F32), (0, 0, 0))
    assert re.shape == (11,) and np.array_equal(re, re2[0]) and np.array_equal(im, im2[0])


def test_table_lookups_agree_with_the_closed_form() -> None:
    s = SubjectParams.from_seed(5)
    y = np.linspace(-80.0, 80.0, 3000).astype(F32).reshape(3, 1000)
    cx, cz = s.cca_centre_f32(y)
    ex, ez = s.cca_centre(y.astype(np.float64))
    assert cx.shape == y.shape and cx.dtype == F32
    assert float(np.abs(cx - ex).max()) < 1e-3 and float(np.abs(cz - ez).max()) < 1e-3  # under a micron
    assert float(np.abs(s.imt_at_f32(y) - s.imt_at(y.astype(np.float64))).max()) < 1e-5


def test_uniform_lookup_is_np_interp_and_clamps_as_it_does() -> None:
    xp = -2.0 + 0.5 * np.arange(9)
    tables = np.stack([np.sin(xp), xp**2])
    y = np.array([-5.0, -2.0, -1.3, 0.0, 0.26, 1.9, 2.0, 7.5], dtype=F32)
    got = kernels.interp_uniform(y, -2.0, 0.5, tables)
    for t in range(2):
        np.testing.assert_allclose(got[t], np.interp(y.astype(np.float64), xp, tables[t]), rtol=1e-6, atol=1e-6)


def test_nan_points_give_nan_never_memory_outside_the_arrays() -> None:
    planes = np.zeros((5, 6, 7, 2), dtype=F32)
    x = np.array([[0.1, np.nan, np.inf, 0.3]], dtype=F32)
    re, im = kernels.sample_lattice(x, np.zeros_like(x), np.zeros_like(x), (0.0, 0.0, 0.0), (0.24, 0.3, 0.12), planes)
    assert np.isnan(re[0, 1:3]).all() and np.isnan(im[0, 1:3]).all() and np.isfinite(re[0, [0, 3]]).all()
    got = kernels.interp_uniform(np.array([np.nan, 0.0], dtype=F32), -1.0, 0.5, np.arange(5.0)[None, :])
    assert np.isnan(got[0, 0]) and got[0, 1] == 2.0


def test_the_firmware_loads_its_motor_kernel_before_its_first_tick() -> None:
    # A first call at the first physics tick would stall the device 0.2 s (cache) to 0.8 s (compile). In a
    # process of its own: in this one an earlier test may have loaded the kernel already.
    import subprocess
    import sys

    code = ("from device.sim.kernels import motor_steps; before = len(motor_steps.signatures); "
            "from device.kinematics import Geometry; from device.sim.firmware import FirmwareConfig, SimFirmware; "
            "SimFirmware(FirmwareConfig(), geometry=Geometry()); print(before, len(motor_steps.signatures))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["0", "1"]
