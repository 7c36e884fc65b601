"""``carotid --version``; no option is taken from an abbreviation (``--headles`` is not ``--headless``)."""

from __future__ import annotations

import pytest

from console.cli import main


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.startswith("carotid 0.")


@pytest.mark.parametrize("argv", [["demo", "--headles"], ["analyze", "x", "--ou", "y"],
                                  ["bench", "sim", "--fram", "3"]])
def test_abbreviations_are_refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and ("unrecognized arguments" in err or "required: --out" in err), err
