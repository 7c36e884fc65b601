"""The conftest guard: an undeclared WARNING or ERROR from our packages' loggers fails the test."""

from __future__ import annotations

import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

PROBE = '''
import logging
import pytest

def test_undeclared_warning():
    logging.getLogger("pipeline.x").warning("boom %d", 1)

def test_undeclared_error_in_a_subpackage():
    logging.getLogger("device.sim.firmware").error("bang")

@pytest.mark.expect_log(r"boom")
def test_declared():
    logging.getLogger("pipeline.x").warning("boom %d", 1)

@pytest.mark.expect_log(r"other")
def test_declared_something_else():
    logging.getLogger("console.app").warning("boom")

@pytest.mark.expect_log()
def test_anything_declared():
    logging.getLogger("layouts").error("whatever")

def test_info_and_foreign_loggers_are_fine():
    logging.getLogger("pipeline").info("fine")
    logging.getLogger("matplotlib").warning("not ours")

def test_host_load_is_fine():
    logging.getLogger("device.serial").warning("a gap that the host did not see (its reader was late)")
'''


def test_the_guard_fails_only_undeclared_records(tmp_path: Path) -> None:
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    (tmp_path / "test_probe.py").write_text(PROBE)
    report = tmp_path / "report.xml"
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--rootdir", str(tmp_path),
                    f"--junitxml={report}", str(tmp_path / "test_probe.py")], cwd=tmp_path, capture_output=True,
                   check=False, timeout=120)
    bad = {case.get("name") for case in ET.parse(report).getroot().iter("testcase")
           if case.find("error") is not None or case.find("failure") is not None}
    assert bad == {"test_undeclared_warning", "test_undeclared_error_in_a_subpackage", "test_declared_something_else"}
