"""Opt-in: a stock ArduCopter or PX4 SITL fleet from a cold boot (issue 14), through
``scripts/stock_sitl.py``.

Skipped unless ``SWARMCTL_ARDUCOPTER`` names a built ``arducopter`` binary, or
``SWARMCTL_PX4`` a built ``px4`` (SIH; how to build either: ``deploy/SITL.md``);
``make test`` never needs them. One seed: three pursuers and a straight-flying intruder,
every one booted with stock parameters. The capture rate over five seeds is the script's
figure (BENCHMARKS.md), not one seed's; what one seed must show is the protocol: every
vehicle found, its streams requested and met, the boot waited for, take-off and
deployment flown, the vehicle's tilt limit read, and an outcome that is not an abort.
Deadline misses are printed, not asserted: a real autopilot in real time on a loaded
host misses some, and the lockstep mock's tests own the 0-miss claim.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
AUTOPILOTS = {
    # flag of scripts/stock_sitl.py, environment variable, system ids, parameters read
    "arducopter": ("--arducopter", "SWARMCTL_ARDUCOPTER", ("1", "2", "3", "101"), ("ANGLE_MAX",)),
    "px4": ("--px4", "SWARMCTL_PX4", ("1", "2", "3", "4"), ("MPC_TILTMAX_AIR",)),
}

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        os.geteuid() != 0 or shutil.which("unshare") is None,
        reason="the fleet runs in a private network namespace (unshare -n, root)",
    ),
    pytest.mark.timeout(600),
]


@pytest.mark.parametrize("autopilot", sorted(AUTOPILOTS))
def test_a_cold_booted_stock_fleet_takes_off_deploys_and_engages(
    autopilot: str, tmp_path: Path
) -> None:
    flag, var, sysids, params_read = AUTOPILOTS[autopilot]
    binary = os.environ.get(var)
    if not binary or not Path(binary).is_file():
        pytest.skip(f"{var} does not name a {autopilot} SITL binary")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "stock_sitl.py"), flag, binary,
         "--seeds", "0", "--out", str(tmp_path)],
        cwd=ROOT,
        env=os.environ | {"PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=580,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (row,) = json.loads((tmp_path / "summary.json").read_text())
    print("deadline misses:", row["deadline_misses"])
    phases = row["phases_wall_s"]
    for phase in ("discovered", "ready", "armed", "climbed", "deployed", "engaged"):
        assert phase in phases, (phase, phases)
    assert row["outcome"] in ("captured", "timeout"), row["reason"]
    result = json.loads((tmp_path / "seed-0" / "result.json").read_text())
    for sysid in sysids:
        for name in ("GLOBAL_POSITION_INT", "ATTITUDE"):
            stream = result["streams"][sysid][name]
            assert stream["met"], (sysid, name, stream)
    params = [e["text"] for e in result["events"] if e["kind"] == "param"]
    for name in params_read:
        assert any(name in t for t in params), params
    if autopilot == "arducopter":
        assert any("GUID_OPTIONS" in t and "-> 8" in t for t in params), params
