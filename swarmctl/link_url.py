"""Where a link goes and how a stream link comes back: link URLs and reconnection.

``parse_link_url`` reads the URLs of :mod:`swarmctl.link` (``udpin:``, ``udp:``,
``udpout:``, ``tcp:`` ``HOST:PORT``, as mavutil writes them) and refuses anything else
with a :class:`~swarmctl.errors.LinkUrlError` that says what was expected;
:class:`Reconnect` is a ``tcp`` link's backoff.
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass
from typing import Literal

from swarmctl.errors import LinkUrlError

__all__ = ["DEFAULT_RECONNECT", "LinkUrl", "Reconnect", "parse_link_url"]

_URL = re.compile(r"^(udpin|udp|udpout|tcp):(\[[^\]]+\]|[^:]+):(\d{1,5})$")


@dataclass(frozen=True)
class Reconnect:
    """Bounded exponential backoff of a ``tcp`` link (wall seconds: the network's time).

    The n-th retry in a row waits ``min(max_delay_s, initial_delay_s * factor**(n-1))``,
    spread by ±``jitter`` (a fraction) so a fleet of links does not retry in lockstep.
    The count restarts once a new connection has delivered a valid MAVLink frame (a
    peer that accepts and at once closes is still backed off). At open, ``start_attempts``
    connection attempts (mavutil's ``mavtcp`` makes 6) before the open fails; after a
    drop, attempts go on until the link is closed. Each attempt is bounded by
    ``connect_timeout_s`` (an unreachable host would otherwise hang on SYN retries).
    """

    initial_delay_s: float = 0.5
    max_delay_s: float = 8.0
    factor: float = 2.0
    jitter: float = 0.1
    start_attempts: int = 6
    connect_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if not (0 < self.initial_delay_s <= self.max_delay_s):
            raise ValueError(
                f"Reconnect: need 0 < initial_delay_s <= max_delay_s, got "
                f"{self.initial_delay_s} and {self.max_delay_s}"
            )
        if not self.factor >= 1.0:
            raise ValueError(f"Reconnect: factor must be >= 1, got {self.factor}")
        if not 0.0 <= self.jitter < 1.0:
            raise ValueError(f"Reconnect: jitter must be in [0, 1), got {self.jitter}")
        if self.start_attempts < 1:
            raise ValueError(f"Reconnect: start_attempts must be >= 1, got {self.start_attempts}")
        if not self.connect_timeout_s > 0:
            raise ValueError(
                f"Reconnect: connect_timeout_s must be > 0, got {self.connect_timeout_s}"
            )

    def delay_s(self, retry: int, rng: random.Random) -> float:
        """The wait before retry number ``retry`` (1, 2, ...) in a row."""
        base = min(self.max_delay_s, self.initial_delay_s * self.factor ** max(retry - 1, 0))
        return base * (1.0 + self.jitter * rng.uniform(-1.0, 1.0))


DEFAULT_RECONNECT = Reconnect()


@dataclass(frozen=True)
class LinkUrl:
    kind: Literal["udpin", "udpout", "tcp"]
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_link_url(url: str) -> LinkUrl:
    """``udpin:0.0.0.0:14550`` -> LinkUrl; anything else is a :class:`LinkUrlError`."""
    m = _URL.match(url.strip())
    if m is None:
        raise LinkUrlError(
            url,
            "expected udpin:HOST:PORT, udpout:HOST:PORT or tcp:HOST:PORT (as mavutil writes them)",
        )
    kind, host, port_text = m.groups()
    port = int(port_text)
    if not 0 <= port <= 65535:
        raise LinkUrlError(url, f"port {port} is out of range 0..65535")
    if kind != "udpin" and kind != "udp" and port == 0:
        raise LinkUrlError(url, "a peer port cannot be 0")
    norm: Literal["udpin", "udpout", "tcp"] = "udpin" if kind == "udp" else kind  # type: ignore[assignment]
    return LinkUrl(norm, host.strip("[]"), port)
