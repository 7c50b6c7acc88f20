"""What every study kind's schema shares: the strict pydantic base (layer 6, the study kinds).

Every section of every kind (``doe``, ``multi``, ``validation``, ``pareto``) derives from :class:`Strict`: an
unknown key is refused (``extra="forbid"``) and a validated configuration cannot change (``frozen``), so that it
can be hashed into a cache key (:mod:`doe_mpc_cvx.keys`) and sent to a worker as it is.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from pydantic import BaseModel, ConfigDict

from ..errors import ConfigError
from .bounds import CrossFieldError


class Strict(BaseModel):
    """Pydantic base of every study schema: unknown keys refused, instances frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True)


@contextmanager
def one_line(prefix: str = "") -> Iterator[None]:
    """A :class:`ConfigError` or :class:`CrossFieldError` of the body re-raised as one :class:`ConfigError` line
    that starts with ``prefix`` (the file's path, the section)."""
    try:
        yield
    except (ConfigError, CrossFieldError) as exc:
        raise ConfigError(f"{prefix}{exc}") from None
