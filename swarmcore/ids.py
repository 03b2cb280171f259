"""Identities shared by the mock and the ground station: who is who on the link.

The embedded mock's ADS-B evaders broadcast from a block of ICAO addresses of their own
(``ADSB_ICAO_BASE + j`` for evader j), so the ground station can default its targets to
them without importing the simulator.
"""

from __future__ import annotations

__all__ = ["ADSB_ICAO_BASE"]

#: First ICAO address of the mock's ADS-B evaders (evader j is ``ADSB_ICAO_BASE + j``).
ADSB_ICAO_BASE = 0xF00000
