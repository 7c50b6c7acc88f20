"""The one way every study kind builds its controller from its configuration (layer 6, the study kinds).

:func:`controller_kwargs` maps a controller section (the doe and validation kinds' ``controller``, the multi kind's
``controller``, a Pareto point) to :class:`~doe_mpc_cvx.control.controller.DoeMpc` keywords; :func:`build_controller`
builds it. An option a section leaves out takes its default from
:class:`~doe_mpc_cvx.control.settings.ControllerSettings`, the same for every kind (backend ``daqp``, whose moves
equal ``cvxpy``'s to 1e-6, tests/test_fastqp.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ..control.settings import OPTIONS
from ..models import Limits

if TYPE_CHECKING:
    from ..control.controller import DoeMpc

#: The keywords a section may hold that :class:`DoeMpc` takes as they are: the designed parameters, the noise and
#: every option but ``q_I`` (a section's ``q_I`` may be a search target: the caller gives the weight).
_TAKEN = ("param", "sigma", *(name for name in OPTIONS if name != "q_I"))


def controller_kwargs(section: Any, limits: Limits | None = None, **overrides: Any) -> dict[str, Any]:
    """:class:`DoeMpc` keywords of a controller section: its fields that ``DoeMpc`` takes (``r`` through its
    ``penalty()`` where it has one) and ``limits``; ``overrides`` win."""
    kwargs: dict[str, Any] = {name: getattr(section, name) for name in _TAKEN if hasattr(section, name)}
    if hasattr(section, "penalty"):
        kwargs["r"] = section.penalty()
    if limits is not None:
        kwargs["limits"] = limits
    return kwargs | overrides


def build_controller(model: Any, section: Any, limits: Limits | None = None, **overrides: Any) -> DoeMpc:
    """The :class:`DoeMpc` of ``model`` with :func:`controller_kwargs`; raises
    :class:`~doe_mpc_cvx.errors.ControllerError` if refused."""
    from ..control.controller import DoeMpc  # lazy: cvxpy, only when a point is computed (not read from a cache)

    return DoeMpc(model, **controller_kwargs(section, limits, **overrides))
