"""The one way every study kind builds its controller from its configuration (layer 6, the study kinds).

:func:`controller_kwargs` maps a controller section (the doe and validation kinds' ``controller``, the multi kind's
``controller``, a Pareto point) to :class:`~doe_mpc_cvx.control.controller.DoeMpc` keywords; :func:`build_controller`
builds it. Every kind has the same default backend, :data:`DEFAULT_BACKEND` (the package's: ``daqp``, whose moves
equal ``cvxpy``'s to 1e-6, tests/test_fastqp.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ..models import Limits

if TYPE_CHECKING:
    from ..control.controller import DoeMpc

#: The backend of every study kind when its file names none.
DEFAULT_BACKEND = "daqp"

#: Keywords a controller section may hold that :class:`DoeMpc` takes as they are.
_PLAIN = ("param", "q_R", "horizon", "sigma", "solver", "slack_penalty", "convexify", "iterations", "reversal_starts")


def resolve_backend(backend: str | None) -> str:
    """None is :data:`DEFAULT_BACKEND`; ``cvxpy`` and ``daqp`` are themselves."""
    return DEFAULT_BACKEND if backend is None else str(backend)


def controller_kwargs(section: Any, limits: Limits | None = None, **overrides: Any) -> dict[str, Any]:
    """:class:`DoeMpc` keywords of a controller section: its fields that ``DoeMpc`` takes (``r`` through its
    ``penalty()`` where it has one), the backend (:func:`resolve_backend`) and ``limits``; ``overrides`` win."""
    kwargs: dict[str, Any] = {name: getattr(section, name) for name in _PLAIN if hasattr(section, name)}
    if hasattr(section, "r"):
        kwargs["r"] = section.penalty() if hasattr(section, "penalty") else section.r
    kwargs["backend"] = resolve_backend(getattr(section, "backend", None))
    if limits is not None:
        kwargs["limits"] = limits
    return kwargs | overrides


def build_controller(model: Any, section: Any, limits: Limits | None = None, **overrides: Any) -> DoeMpc:
    """The :class:`DoeMpc` of ``model`` with :func:`controller_kwargs`; raises
    :class:`~doe_mpc_cvx.errors.ControllerError` if refused."""
    from ..control.controller import DoeMpc  # lazy: cvxpy, only when a point is computed (not read from a cache)

    return DoeMpc(model, **controller_kwargs(section, limits, **overrides))
