"""Opt-in: a stock ArduCopter SITL fleet from a cold boot (issue 14), through
``scripts/stock_sitl.py``.

Skipped unless ``SWARMCTL_ARDUCOPTER`` names a built ``arducopter`` binary (how to build
one: ``deploy/SITL.md``); ``make test`` never needs it. One seed: three pursuers and a
straight-flying intruder, every one booted with its parameters wiped to the stock
defaults. The capture rate over five seeds is the script's figure (BENCHMARKS.md), not
one seed's; what one seed must show is the protocol: every vehicle found, its streams
requested and met, the boot waited for, take-off and deployment flown, the policy's loop
at its rate with no deadline missed, and an outcome that is not an abort.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ARDUCOPTER = os.environ.get("SWARMCTL_ARDUCOPTER")
ROOT = Path(__file__).resolve().parents[1]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not ARDUCOPTER or not Path(ARDUCOPTER).is_file(),
        reason="SWARMCTL_ARDUCOPTER does not name an arducopter SITL binary",
    ),
    pytest.mark.skipif(
        os.geteuid() != 0 or shutil.which("unshare") is None,
        reason="the fleet runs in a private network namespace (unshare -n, root)",
    ),
    pytest.mark.timeout(600),
]


def test_a_cold_booted_stock_fleet_takes_off_deploys_and_engages(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "stock_sitl.py"),
            "--arducopter",
            str(ARDUCOPTER),
            "--seeds",
            "0",
            "--out",
            str(tmp_path),
        ],
        cwd=ROOT,
        env=os.environ | {"PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=580,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (row,) = json.loads((tmp_path / "summary.json").read_text())
    phases = row["phases_wall_s"]
    for phase in ("discovered", "ready", "armed", "climbed", "deployed", "engaged"):
        assert phase in phases, (phase, phases)
    assert row["outcome"] in ("captured", "timeout"), row["reason"]
    assert row["deadline_misses"] == 0
    result = json.loads((tmp_path / "seed-0" / "result.json").read_text())
    for sysid in ("1", "2", "3", "101"):
        for name in ("GLOBAL_POSITION_INT", "ATTITUDE"):
            stream = result["streams"][sysid][name]
            assert stream["met"], (sysid, name, stream)
    params = [e["text"] for e in result["events"] if e["kind"] == "param"]
    assert any("GUID_OPTIONS" in t and "-> 8" in t for t in params), params
    assert any("ANGLE_MAX" in t for t in params), params
