"""Pursuers that leave the team during an episode.

Out of the team means what the bridge does with a stale pursuer and what PX4's
offboard-loss failsafe does with the vehicle: the policy no longer sees it (``p_active``
false: the BRNN reads the smaller team), it stops where it is, and the capture rule and
the evaders no longer count it. The world draws, per episode, the time at which each
pursuer leaves (``inf``: never) and takes it out at the first step at or after it.

- ``TeamLoss``: an evaluation's loss, ``count`` pursuers out from ``at_s`` seconds
  (``swarmctl eval --team-loss K@S``); which pursuers: ``pursuers`` (indices from 0) or,
  when None, ``count`` pursuers drawn at random per episode (the same for every policy);
- ``TeamDropout``: training's random dropout: with probability ``prob`` an episode
  loses between one and ``max_count`` random pursuers, each at a time drawn uniformly
  in ``at_s``.
"""

from __future__ import annotations

import math
import re

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["TeamDropout", "TeamLoss", "check_team_loss", "parse_team_loss"]


class TeamLoss(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    count: int = Field(ge=1, description="pursuers taken out of the team")
    at_s: float = Field(ge=0, description="episode time they leave at")
    pursuers: tuple[int, ...] | None = Field(
        None, description="which (indices from 0); None: count random pursuers per episode"
    )

    @model_validator(mode="after")
    def _check(self) -> TeamLoss:
        if self.pursuers is not None:
            if len(self.pursuers) != self.count or len(set(self.pursuers)) != self.count:
                raise ValueError(f"pursuers {self.pursuers}: give {self.count} distinct indices")
            if min(self.pursuers) < 0:
                raise ValueError(f"pursuers {self.pursuers}: indices start at 0")
        return self

    @property
    def label(self) -> str:
        return f"{self.count}@{self.at_s:g}"


class TeamDropout(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    prob: float = Field(0.5, ge=0, le=1, description="probability an episode loses pursuers")
    max_count: int = Field(1, ge=1, description="at most this many pursuers leave an episode")
    at_s: tuple[float, float] = Field((5.0, 40.0), description="range of the leaving times [s]")

    @model_validator(mode="after")
    def _check(self) -> TeamDropout:
        lo, hi = self.at_s
        if not 0 <= lo <= hi:
            raise ValueError(f"at_s: [{lo}, {hi}] must be a range of times from 0")
        return self


_SPEC = re.compile(r"^\s*(\d+)\s*@\s*(-?\s*(?:\d+(?:\.\d*)?|\.\d+))\s*s?\s*$")


def parse_team_loss(spec: str) -> TeamLoss:
    """``K@S`` (K pursuers out from S seconds, e.g. ``1@10``) as a :class:`TeamLoss`."""
    m = _SPEC.match(spec)
    if m is None:
        raise ValueError(
            f"team loss {spec!r}: expected K@S, K pursuers out from S seconds (e.g. 1@10)"
        )
    count, at_s = int(m.group(1)), float(m.group(2).replace(" ", ""))
    if at_s < 0:
        raise ValueError(f"team loss {spec!r}: S is a time from the start, at least 0")
    if count < 1:
        raise ValueError(f"team loss {spec!r}: K must be at least 1")
    if not math.isfinite(at_s):
        raise ValueError(f"team loss {spec!r}: S must be a finite time")
    return TeamLoss(count=count, at_s=at_s)


def check_team_loss(
    loss: TeamLoss | TeamDropout, n_pursuers: int, capture_count: int, scenario: str
) -> None:
    """Refuse a loss that leaves too few pursuers to capture anything (ValueError)."""
    count = loss.count if isinstance(loss, TeamLoss) else loss.max_count
    left = n_pursuers - count
    what = "team loss" if isinstance(loss, TeamLoss) else "team dropout max_count"
    if left < 0:
        raise ValueError(f"{what} of {count}: {scenario} has only {n_pursuers} pursuers")
    if left < capture_count:
        raise ValueError(
            f"{what} of {count} leaves {left} of {scenario}'s {n_pursuers} pursuers, fewer "
            f"than capture.count ({capture_count}): no evader could be captured"
        )
    if isinstance(loss, TeamLoss) and loss.pursuers is not None:
        bad = [i for i in loss.pursuers if i >= n_pursuers]
        if bad:
            raise ValueError(f"team loss pursuers {bad}: {scenario} has {n_pursuers} (from 0)")
