"""Where the API may listen: address parsing and the no-token-off-loopback rule.

Kept free of FastAPI so that ``swarmctl engage`` checks its options without loading it.
"""

from __future__ import annotations

import ipaddress

__all__ = ["BindRefused", "check_bind", "is_loopback", "parse_api_address"]


class BindRefused(ValueError):
    """A non-loopback API address without a token."""

    def __init__(self, host: str) -> None:
        self.host = host
        super().__init__(
            f"refusing to serve the API on {host} without a token: anyone on the network could "
            "swap the policy or stop the engagement; set --token or SWARMCTL_TOKEN, or bind "
            "127.0.0.1"
        )


def parse_api_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080`` for IPv6) -> ``(host, port)``."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--api {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    return host, int(port)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def check_bind(host: str, token: str | None) -> None:
    if not token and not is_loopback(host):
        raise BindRefused(host)
