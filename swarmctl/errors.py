"""Exceptions of the ground station: one small hierarchy, data as attributes."""

from __future__ import annotations

from collections.abc import Iterable

__all__ = [
    "CommandError",
    "CommandRejected",
    "CommandTimeout",
    "DiscoveryTimeout",
    "EngagementError",
    "ForwardUrlError",
    "LinkError",
    "LinkUrlError",
    "ParamError",
    "SwarmctlError",
]


class SwarmctlError(Exception):
    """Base class of every error raised by ``swarmctl``."""


class LinkError(SwarmctlError):
    """A MAVLink link could not be opened or used; ``url`` names it."""

    def __init__(self, url: str, reason: str) -> None:
        self.url = url
        self.reason = reason
        super().__init__(f"link {url}: {reason}")


class LinkUrlError(LinkError):
    """A connection URL is not one of ``udpin:``, ``udpout:``, ``tcp:`` HOST:PORT."""


class ForwardUrlError(SwarmctlError, ValueError):
    """A ``--forward`` target is not ``udp:HOST:PORT``; ``url`` and ``reason`` say why."""

    def __init__(self, url: str, reason: str) -> None:
        self.url = url
        self.reason = reason
        super().__init__(f"forward target {url!r}: {reason}")


class CommandError(SwarmctlError):
    """A vehicle command failed; ``sysid`` and ``command`` (MAV_CMD id) name it."""

    def __init__(self, sysid: int, command: int, message: str) -> None:
        self.sysid = sysid
        self.command = command
        super().__init__(message)


class CommandRejected(CommandError):
    """The vehicle answered COMMAND_ACK with a result other than ACCEPTED."""

    def __init__(self, sysid: int, command: int, result: int, result_name: str) -> None:
        self.result = result
        self.result_name = result_name
        super().__init__(
            sysid, command, f"vehicle {sysid} rejected command {command}: {result_name} ({result})"
        )


class CommandTimeout(CommandError):
    """No COMMAND_ACK (or no confirmation) came after ``attempts`` tries."""

    def __init__(self, sysid: int, command: int, attempts: int, what: str = "COMMAND_ACK") -> None:
        self.attempts = attempts
        self.what = what
        super().__init__(
            sysid,
            command,
            f"vehicle {sysid}: no {what} for command {command} after {attempts} attempts",
        )


class ParamError(SwarmctlError):
    """A parameter could not be read or set (``sysid``, ``name``, ``reason``)."""

    def __init__(self, sysid: int, name: str, reason: str) -> None:
        self.sysid = sysid
        self.name = name
        self.reason = reason
        super().__init__(f"vehicle {sysid} parameter {name}: {reason}")


class DiscoveryTimeout(SwarmctlError):
    """Some vehicles never sent a heartbeat (or a usable position); ``missing`` lists them."""

    def __init__(self, missing: Iterable[int], waited_s: float, what: str = "heartbeat") -> None:
        self.missing = sorted(missing)
        self.waited_s = waited_s
        self.what = what
        ids = ", ".join(str(s) for s in self.missing)
        super().__init__(f"no {what} from system id(s) {ids} within {waited_s:.1f} s")


class EngagementError(SwarmctlError):
    """An engagement cannot start or go on; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)
