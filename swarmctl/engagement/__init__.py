"""One engagement, start to end, over a :class:`~swarmctl.bridge.Bridge`.

Split by concern: :mod:`.result` (the config, the event log, the result),
:mod:`.lifecycle` (discovery, switching in, judging, holding at the end),
:mod:`.takeoff` (getting grounded pursuers up and to their deployment) and
:mod:`.health` (stale links, lost vehicles, their failsafes and their rejoining).
"""

from swarmctl.engagement.lifecycle import run_engagement
from swarmctl.engagement.result import EngagementConfig, EngagementResult, Event, Outcome

__all__ = ["EngagementConfig", "EngagementResult", "Event", "Outcome", "run_engagement"]
