"""The output grid against PLUS's own reference volumes, and the compiled LINEAR MEAN loop against the numpy
formulation.

The reference volumes themselves are not in ``../shared`` (PLUS's tests compare them byte for byte); their
grids are (columns x rows x slices, from the volumes' headers, issue 17): the four ``VolumeReconstructionOnly``
regression tests follow the ``nearest`` extent rule, the two older configurations ``truncate``. Origin and
spacing are the same as ours for all six. Skipped where ``../shared/data/plus`` is absent.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from console.benchmarks.reconstruct import CASES
from pipeline import freehand
from pipeline.freehand import ReconstructionConfig, extent_from_span, image_to_reference_from_sweep, output_geometry
from pipeline.freehand_compound import Compounder
from pipeline.freehand_paste import Paster

ORIGINS = {  # mm, as PLUS writes them (Offset), the minimum over the clipped frames' corners
    "SpinePhantomFreehand.igs.mha": (-74.521700, 165.573424, 29.071965),
    "NwirePhantomFreehand.igs.mha": (-22.257338, -137.793465, -58.582850),
}
SONIX_ORIGIN = (-57.027188, 168.545463, 30.538443)  # its clip rectangle is inside the image


def plus_dir():
    from console.paths import shared_data_dir

    base = shared_data_dir()
    d = None if base is None else base / "plus"
    return d if d is not None and all((d / c.config).is_file() and (d / c.sequence).is_file() for c in CASES) \
        else None


def test_extent_rules():
    s = np.array([146.317, 105.5, 103.852, 7.0, 0.0])
    np.testing.assert_array_equal(extent_from_span(s, "nearest"), [146, 106, 104, 7, 0])
    np.testing.assert_array_equal(extent_from_span(s, "truncate"), [146, 105, 103, 7, 0])
    np.testing.assert_array_equal(extent_from_span(s, "ceil"), [147, 106, 104, 7, 0])
    with pytest.raises(ValueError, match="extent rule"):
        ReconstructionConfig(extent_rule="round")


@pytest.mark.needs_data
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_grid_is_plus_reference_grid(case):
    from pipeline.plus import read_plus_config, read_plus_sweep

    d = plus_dir()
    if d is None:
        pytest.skip("PLUS data not available: ../shared/data/plus is absent")
    cfg = read_plus_config(d / case.config)
    sweep = read_plus_sweep(d / case.sequence, cfg)
    rc = replace(cfg.reconstruction, extent_rule=case.extent_rule)
    origin, dims = output_geometry(image_to_reference_from_sweep(sweep), sweep.shape, rc)
    assert dims == case.plus_dimensions
    expected = SONIX_ORIGIN if "SonixRP" in case.name else ORIGINS[case.sequence]
    np.testing.assert_allclose(origin, expected, rtol=0, atol=5e-7)
    assert rc.output_spacing_mm == (0.5, 0.5, 0.5)


@pytest.mark.needs_data
@pytest.mark.parametrize("name", ["SpinePhantomFreehandReconstructionOnly", "SonixRP_TRUS_D70mm_LN_MEAN",
                                  "NwirePhantomFreehand_vtkVolumeReconstructorTest2"])
def test_compiled_linear_mean_is_the_numpy_one_on_plus_data(name):
    from pipeline.plus import read_plus_config, read_plus_sweep

    d = plus_dir()
    if d is None:
        pytest.skip("PLUS data not available: ../shared/data/plus is absent")
    case = next(c for c in CASES if c.name == name)
    cfg = read_plus_config(d / case.config)
    sweep = read_plus_sweep(d / case.sequence, cfg)
    m = image_to_reference_from_sweep(sweep)
    pick = np.arange(0, len(sweep), max(1, len(sweep) // 4))[:4]  # a few frames spread over the sweep
    rc = replace(cfg.reconstruction, fill_holes=False, extent_rule=case.extent_rule)
    fast = freehand.reconstruct(sweep.frames[pick], m[pick], rc)
    # the numpy formulation: the frame's events in PLUS's order, then the vectorised running means
    origin, dims = output_geometry(m[pick], sweep.shape, rc)
    paster = Paster(sweep.shape, origin, dims, rc)
    plain = Compounder(dims[0] * dims[1] * dims[2], rc)
    for i in pick:
        plain.add(paster.events(sweep.frames[i], m[i]))
    shape = (dims[2], dims[1], dims[0])
    np.testing.assert_array_equal(fast.accumulation, plain.acc.reshape(shape))
    np.testing.assert_array_equal(fast.volume.data, plain.out.reshape(shape))
    assert fast.volume.data.any()
