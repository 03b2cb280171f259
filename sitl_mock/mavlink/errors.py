"""Exceptions of the mock SITL."""

from __future__ import annotations

from swarmcore.errors import CoreError

__all__ = ["SitlConfigError", "SitlError"]


class SitlError(CoreError):
    """Base class of the mock SITL's errors."""


class SitlConfigError(SitlError):
    """An option of :class:`~sitl_mock.mavlink.MockSitl` is invalid.

    ``option`` names the option and ``value`` carries what was given.
    """

    def __init__(self, option: str, value: object, problem: str) -> None:
        self.option = option
        self.value = value
        self.problem = problem
        super().__init__(f"invalid mock SITL option {option}={value!r}: {problem}")
