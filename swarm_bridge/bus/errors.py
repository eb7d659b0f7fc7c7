"""`BusError`: a bus setup problem a user can fix (its own module, so every part of the bus can
raise it without importing the session module)."""

from __future__ import annotations

from swarm_bridge.errors import UserError

__all__ = ["BusError"]


class BusError(UserError):
    """A bus setup problem a user can fix (port in use, bad config file, unreachable router)."""
