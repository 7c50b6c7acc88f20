"""What every study kind's schema shares: the strict pydantic base (layer 6, the study kinds).

Every section of every kind (``doe``, ``multi``, ``validation``, ``pareto``) derives from :class:`Strict`: an
unknown key is refused (``extra="forbid"``) and a validated configuration cannot change (``frozen``), so that it
can be hashed into a cache key (:mod:`doe_mpc_cvx.keys`) and sent to a worker as it is.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Strict(BaseModel):
    """Pydantic base of every study schema: unknown keys refused, instances frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True)
