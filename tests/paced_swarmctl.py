"""``swarmctl`` with its lockstep clock paced, for the tests that talk to a flying
engagement in real time from another process (REST, MQTT, signals).

``python tests/paced_swarmctl.py X ARGS...`` runs ``swarmctl ARGS...``; an engagement
flown with ``--speedup max`` (or ``speedup = "max"`` in a serve config) is in lockstep
as usual, mock and bridge never stale however slow the host, and its simulated time
runs at most ``X`` times real time, so it is still flying when the test speaks. This
is conftest's ``paced_lockstep`` for a subprocess: the command, its options and its
output are the real ones; only the clock's pace is set.
"""

from __future__ import annotations

import sys
from typing import Any


def main() -> None:
    max_speedup = float(sys.argv[1])

    import swarmctl.embedded
    from swarmcore.clock import VirtualClock
    from swarmctl.cli import main as swarmctl_main

    class Paced(VirtualClock):
        def __init__(self, **kw: Any) -> None:
            super().__init__(max_speedup=max_speedup, **kw)

    swarmctl.embedded.VirtualClock = Paced  # type: ignore[misc]
    sys.argv = ["swarmctl", *sys.argv[2:]]
    swarmctl_main()


if __name__ == "__main__":
    main()
