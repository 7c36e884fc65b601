"""Any input ``carotid analyze`` takes, as a :class:`pipeline.sweep.Sweep`: a sweep folder, an ``.rrd``
recording, a PLUS ``.mha`` sequence or a DICOM cine loop (the readers are ``pipeline.sweep``,
``pipeline.recording``, ``pipeline.plus`` and ``pipeline.dicom``; this module only chooses among them).

A new input format is a reader returning a ``Sweep``, hooked into :func:`load_input`.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.sweep import Sweep, SweepFormatError, read_sweep


def load_input(path: str | Path, *, with_truth: bool = True, plus_config: str | Path | None = None,
               frame_spacing_mm: float | None = None, teleop: bool = False) -> Sweep:
    """A sweep folder, an ``.rrd`` recording, a PLUS ``.mha`` sequence (through ``pipeline.plus``, with its
    device-set XML ``plus_config`` where the calibration lives there) or a DICOM cine loop (``pipeline.dicom``:
    pose unknown, frames stacked ``frame_spacing_mm`` apart) as a :class:`Sweep`; a clear ``ValueError`` when
    it is none of them."""
    from pipeline.recording import read_sweep_rrd

    p = Path(path)
    if p.is_dir():
        return read_sweep(p, with_truth=with_truth)
    if p.is_file():
        if p.suffix.lower() == ".rrd":
            return read_sweep_rrd(p, with_truth=with_truth, teleop=teleop)
        if p.suffix.lower() in (".mha", ".mhd"):
            from pipeline.plus import read_plus_sweep  # part of this package: it cannot be missing

            sweep: Sweep = read_plus_sweep(p, plus_config)
            return sweep
        from pipeline.dicom import is_dicom, read_dicom_sweep

        if is_dicom(p):
            dicom_sweep: Sweep = read_dicom_sweep(p, frame_spacing_mm=frame_spacing_mm)
            return dicom_sweep
        raise SweepFormatError(f"{p} is neither a sweep folder nor an .rrd recording (nor a PLUS .mha sequence or "
                               "a DICOM file)")
    raise SweepFormatError(f"{p} does not exist; give a sweep folder or an .rrd recording")
