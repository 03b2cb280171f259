"""Flight records: a MAVLink telemetry log, the JSON result, a trajectory figure.

The ``.tlog`` is the format MAVProxy and QGroundControl write and pymavlink's
``mavlogdump.py`` reads: each frame, received or sent, preceded by its wall-clock time
as an 8-byte big-endian count of microseconds since the Unix epoch. On the lockstep
clock (``--speedup max``) the stamps are simulated time since a fixed epoch
(:data:`LOCKSTEP_EPOCH_UNIX_S`), so the same seed writes the same file, byte for byte.
"""

from __future__ import annotations

import json
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["LOCKSTEP_EPOCH_UNIX_S", "TlogWriter", "write_record", "write_trajectory_png"]

_STAMP = struct.Struct(">Q")
#: 2026-01-01T00:00:00Z: where a lockstep record's simulated time starts
LOCKSTEP_EPOCH_UNIX_S = 1_767_225_600.0


class TlogWriter:
    """Appends frames to a .tlog; use as the links' ``recorder``. Not thread-safe (the
    links call it from the event loop only)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: IO[bytes] = path.open("wb")
        self.frames = 0
        self._unix_s: Callable[[], float] = time.time

    def use_clock(self, now_s: Callable[[], float]) -> None:
        """Stamp with ``LOCKSTEP_EPOCH_UNIX_S + now_s()`` (a lockstep clock's ``now``)."""
        self._unix_s = lambda: LOCKSTEP_EPOCH_UNIX_S + now_s()

    def __call__(self, frame: bytes) -> None:
        if self._file.closed:
            return
        self._file.write(_STAMP.pack(round(self._unix_s() * 1e6)) + frame)
        self.frames += 1

    def close(self) -> None:
        self._file.close()


def write_trajectory_png(
    path: Path,
    trajectory: list[tuple[float, Any, Any]],
    title: str,
    pursuer_ids: list[int],
    target_ids: list[int],
) -> None:
    """3D view plus XY, XZ and YZ projections of every vehicle's ENU track."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 10))
    ax3 = fig.add_subplot(2, 2, 1, projection="3d")
    views = [fig.add_subplot(2, 2, k) for k in (2, 3, 4)]
    if trajectory:
        p = np.stack([t[1] for t in trajectory])  # (T, Np, 3)
        e = np.stack([t[2] for t in trajectory])  # (T, Ne, 3)
        tracks = [(p[:, i], f"P{s}", "tab:blue") for i, s in enumerate(pursuer_ids)]
        tracks += [(e[:, j], f"E{s}", "tab:red") for j, s in enumerate(target_ids)]
        for xyz, label, color in tracks:
            ax3.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], color=color, lw=1)
            ax3.scatter(*xyz[-1], color=color, s=12)
            for ax, (a, b) in zip(views, ((0, 1), (0, 2), (1, 2)), strict=True):
                ax.plot(xyz[:, a], xyz[:, b], color=color, lw=1)
                ax.plot(xyz[0, a], xyz[0, b], "o", color=color, ms=3)
                ax.annotate(label, (xyz[-1, a], xyz[-1, b]), fontsize=7)
    ax3.set_xlabel("east m")
    ax3.set_ylabel("north m")
    ax3.set_zlabel("up m")
    for ax, (xl, yl) in zip(
        views, (("east m", "north m"), ("east m", "up m"), ("north m", "up m")), strict=True
    ):
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.grid(True, lw=0.3)
    views[0].set_aspect("equal", adjustable="datalim")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_record(
    directory: Path, result: Any, pursuer_ids: list[int], target_ids: list[int]
) -> dict[str, str]:
    """The JSON result and the trajectory PNG beside the .tlog; returns their paths."""
    directory.mkdir(parents=True, exist_ok=True)
    res_path = directory / "result.json"
    res_path.write_text(json.dumps(result.as_dict(), indent=2) + "\n", encoding="utf-8")
    png = directory / "trajectory.png"
    write_trajectory_png(
        png,
        result.trajectory,
        f"{result.scenario} — {result.policy}: {result.outcome}",
        pursuer_ids,
        target_ids,
    )
    return {"result": str(res_path), "trajectory": str(png)}
