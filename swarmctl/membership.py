"""Who flies: the one record of every pursuer's membership and every target's play.

The controller owns a :class:`Membership` and is the only writer; the engagement (and
the service) changes it through the controller's methods, each of which says what may
change and refuses what may not:

- ``standby`` -> ``active`` (:meth:`Membership.include`): flies with the team, its row of
  ``TeamState.p_active`` on (when its telemetry is fresh);
- ``active`` -> ``excluded`` (:meth:`Membership.exclude`, with a reason: ``stale``,
  ``failsafe``...): still counted in the team (the capture rule's quorum waits for it),
  no longer flown by the policy (level hover setpoints while it is streamed);
- ``excluded`` -> ``rejoining`` -> ``active`` (:meth:`Membership.begin_rejoin`, then
  ``include``): its link is back, it is being switched in (``end_rejoin``: it was not);
- any -> ``released`` (:meth:`Membership.release`): a pilot or a failure took it; never
  commanded again, never included again.

Streaming (who receives setpoints) is a separate flag: a pursuer is streamed level
setpoints before it joins (PX4 wants a setpoint stream before OFFBOARD) and while a short
gap lasts, and not once it is lost or released. Targets are ``playing`` until captured.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

__all__ = ["Member", "Membership", "MembershipError", "Status"]


class Status(StrEnum):
    STANDBY = "standby"
    ACTIVE = "active"
    EXCLUDED = "excluded"
    REJOINING = "rejoining"
    RELEASED = "released"


#: The statuses counted in the team (the capture rule's quorum, the undermanned check).
COUNTED = frozenset({Status.ACTIVE, Status.EXCLUDED, Status.REJOINING})


class MembershipError(ValueError):
    """A membership change that the rules do not allow (a released pursuer included...)."""


@dataclass
class Member:
    sysid: int
    slot: int
    status: Status = Status.STANDBY
    reason: str = ""  # why excluded / released
    since_s: float = 0.0  # when the status (or, excluded, the reason) last changed


class Membership:
    """Pursuers by system id (slots in ``pursuer_ids`` order), targets by slot."""

    def __init__(self, pursuer_ids: Iterable[int], n_targets: int) -> None:
        ids = list(pursuer_ids)
        self._members = {s: Member(s, i) for i, s in enumerate(ids)}
        self._streaming: set[int] = set()
        self._flying = np.zeros(len(ids), dtype=bool)
        self._playing = np.ones(n_targets, dtype=bool)
        # Read-only views for the readers (the live view, the API, the tick).
        self._flying_view = self._flying.view()
        self._flying_view.flags.writeable = False
        self._playing_view = self._playing.view()
        self._playing_view.flags.writeable = False

    # ------------------------------------------------------------------ reading
    def __getitem__(self, sysid: int) -> Member:
        try:
            return self._members[sysid]
        except KeyError:
            raise MembershipError(f"system id {sysid} is not a pursuer of this bridge") from None

    def status(self, sysid: int) -> Status:
        return self[sysid].status

    def ids(self, *statuses: Status) -> set[int]:
        return {s for s, m in self._members.items() if m.status in statuses}

    @property
    def team(self) -> set[int]:
        """Counted in the team: active, excluded for a while, or rejoining."""
        return {s for s, m in self._members.items() if m.status in COUNTED}

    @property
    def streaming(self) -> frozenset[int]:
        return frozenset(self._streaming)

    def is_streaming_any(self) -> bool:
        return bool(self._streaming)

    def is_streaming(self, sysid: int) -> bool:
        return sysid in self._streaming

    @property
    def flying(self) -> np.ndarray:
        """``(Np,)`` bool, read-only: active pursuers by slot (TeamState.p_active before
        the freshness of their telemetry is applied)."""
        return self._flying_view

    @property
    def playing(self) -> np.ndarray:
        """``(Ne,)`` bool, read-only: targets still to be captured, by slot."""
        return self._playing_view

    # ------------------------------------------------------------------ changing
    def _set(self, m: Member, status: Status, reason: str, now_s: float) -> None:
        m.status, m.reason, m.since_s = status, reason, now_s
        self._flying[m.slot] = status is Status.ACTIVE

    def include(self, sysid: int, now_s: float) -> None:
        m = self[sysid]
        if m.status is Status.RELEASED:
            raise MembershipError(f"pursuer {sysid} was released ({m.reason}): never again")
        self._set(m, Status.ACTIVE, "", now_s)

    def exclude(self, sysid: int, reason: str, now_s: float) -> bool:
        """Out of the policy's team, still counted; False (no change) unless active."""
        m = self[sysid]
        if m.status is not Status.ACTIVE:
            return False
        self._set(m, Status.EXCLUDED, reason, now_s)
        return True

    def begin_rejoin(self, sysid: int, now_s: float) -> None:
        m = self[sysid]
        if m.status not in (Status.EXCLUDED, Status.ACTIVE):
            raise MembershipError(f"pursuer {sysid} is {m.status}: it cannot rejoin")
        self._set(m, Status.REJOINING, m.reason, now_s)

    def end_rejoin(self, sysid: int, now_s: float) -> None:
        """A rejoin that did not finish (the engagement ended): excluded again."""
        m = self[sysid]
        if m.status is Status.REJOINING:
            self._set(m, Status.EXCLUDED, m.reason, now_s)

    def release(self, sysid: int, reason: str, now_s: float) -> None:
        m = self[sysid]
        self._set(m, Status.RELEASED, reason, now_s)
        self._streaming.discard(sysid)

    def start_streaming(self, sysid: int) -> None:
        m = self[sysid]
        if m.status is Status.RELEASED:
            raise MembershipError(f"pursuer {sysid} was released ({m.reason}): no setpoints")
        self._streaming.add(sysid)

    def stop_streaming(self, sysid: int | None = None) -> None:
        """Stop one pursuer's setpoints, or everyone's (``None``)."""
        if sysid is None:
            self._streaming.clear()
        else:
            self._streaming.discard(self[sysid].sysid)

    def capture(self, slot: int) -> None:
        self._playing[slot] = False
