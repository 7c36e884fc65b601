#!/usr/bin/env bash
# Creates (or refreshes) the virtual environment at .venv in the repository root and installs the project.
# Usage: bash scripts/setup.sh          runtime only
#        bash scripts/setup.sh --dev    plus test and lint tools
# Idempotent: a second run with an unchanged pyproject.toml does nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
extra=""
[ "${1:-}" = "--dev" ] && extra="[dev]"
py=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($py --version)" >&2
  "$py" -m venv .venv
fi
stamp=".venv/.carotid-installed${extra:+-dev}"
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && .venv/bin/python -c "import console, device, pipeline" 2>/dev/null; then
  exit 0
fi
echo "setup: installing into .venv (first run takes a few minutes)" >&2
.venv/bin/python -m pip install -q --upgrade pip
# torch first and exactly pinned: the CPU build of 2.13.0 lies on local disk; anything looser downloads GBs.
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".$extra"
# Forward kinematics' compiled tracking path (device/kinematics_kernel.py) and the simulated scanner's lattice and
# table kernels (device/sim/kernels.py), cached beside their source: compiled here once (a few seconds) rather
# than by the first demo's console, simulated firmware and scanner at the same time.
.venv/bin/python -c "from device.kinematics import Kinematics; Kinematics(); from device.sim import kernels; kernels.warm()" \
  || echo "setup: the compiled kernels did not compile now; the first session compiles them" >&2
echo "$want" > "$stamp"
