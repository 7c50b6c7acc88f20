"""Exact discretisation, parameter sensitivities and Fisher information (paper sections 2.2-2.3).

* :func:`discretise` applies the zero-order hold to model and sensitivity model at once through the block
  exponential of eq. (6) (never Euler: the cathode's time constant is close to ``dt``).
* :class:`DiscreteSensitivityModel` propagates eqs. (7a)-(7d) (with the errata listed in docs/method.md:
  ``xi' = A_th x + A xi + b_th u`` and ``psi = c_m,th x + c_m xi``).
* :func:`fisher_information` is the sampled Fisher information of eq. (5), or the Fisher-information matrix
  (sum of outer products) for several parameters.
* :class:`AugmentedModel` is the incremental model of eq. (18) and :func:`condense` its condensed predictions
  ``Y = F x + Phi dU + c_psi psi_0`` (eqs. 19-20).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import SignalError
from ..models import LinearGreyBoxModel, StateSpace

DEFAULT_DT = 0.1  # s, the paper's sample time (the cathode's ``ModelInfo.sample_time_s``)


def sample_time(model: object, dt: float | None) -> float:
    """``dt`` if given, else the model's own sample time (``model.info.sample_time_s``); never a silent default.

    Raises :class:`SignalError` when neither is there, or when the sample time is not a positive number of seconds.
    """
    if dt is None:
        dt = getattr(getattr(model, "info", None), "sample_time_s", None)
        if dt is None:
            raise SignalError(f"{type(model).__name__} has no sample time: pass dt= (seconds), or give the model "
                              "ModelInfo(sample_time_s=...)")
    if isinstance(dt, bool) or not np.isfinite(dt) or dt <= 0:
        raise SignalError(f"sample time dt = {dt!r} s must be a positive number of seconds")
    return float(dt)


@dataclass(frozen=True)
class DiscreteSensitivityModel:
    """Zero-order-hold model and sensitivity model for the parameters ``params`` (eqs. 6-7).

    Attributes
    ----------
    Ad, Bd, C, D
        Discrete deviation model ``x+ = Ad x + Bd u``, ``y = C x + D u`` (eq. 7a-b), the sample seeing the input
        held before it (``D`` zero without a feedthrough).
    Ad_th, Bd_th, C_th, D_th
        Per-parameter stacks, shapes (P, n, n), (P, n, m), (P, p, n), (P, p, m) (eq. 7c-d).
    psi0
        Operating-point output sensitivities ``dy0/dtheta``, shape (P, p).
    theta
        Nominal parameter values, shape (P,).
    """

    params: tuple[str, ...]
    dt: float
    Ad: np.ndarray
    Bd: np.ndarray
    C: np.ndarray
    Ad_th: np.ndarray
    Bd_th: np.ndarray
    C_th: np.ndarray
    psi0: np.ndarray
    theta: np.ndarray
    u0: np.ndarray
    y0: np.ndarray
    D: np.ndarray
    D_th: np.ndarray

    @property
    def n_states(self) -> int:
        return self.Ad.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.Bd.shape[1]

    @property
    def n_outputs(self) -> int:
        return self.C.shape[0]

    def simulate(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Absolute outputs ``y_1 .. y_N`` (N, p) and total sensitivities ``psi_k = dy_k/dtheta`` (N, P, p) for
        absolute inputs ``u_0 .. u_{N-1}`` ((N,) or (N, m)) from the operating point; ``u_k`` is held over ``[k dt,
        (k+1) dt)``, so sample ``k`` follows ``u_{k-1}``."""
        u_dev = as_input_matrix(u, self.n_inputs) - self.u0
        n, n_p = self.n_states, len(self.params)
        # eqs. (7a, 7c) as one recursion w_{k+1} = Phi w_k + Gamma u_k of w = [x; xi_1; ..; xi_P]: one product a sample
        phi = np.kron(np.eye(n_p + 1), self.Ad)
        phi[n:, :n] = self.Ad_th.reshape(n_p * n, n)
        drive = u_dev @ np.vstack([self.Bd, self.Bd_th.reshape(n_p * n, -1)]).T
        w = np.empty_like(drive)
        w_k = np.zeros(drive.shape[1])
        for k, drive_k in enumerate(drive):
            w[k] = w_k = phi @ w_k + drive_k
        x, xi = w[:, :n], w[:, n:].reshape(-1, n_p, n)
        y = self.y0 + x @ self.C.T + u_dev @ self.D.T  # eq. (7b) with the feedthrough of u_k
        psi = (self.psi0 + np.einsum("ipn,kn->kip", self.C_th, x) + np.einsum("kin,pn->kip", xi, self.C)
               + np.einsum("ipm,km->kip", self.D_th, u_dev))  # eq. (7d), errata
        return y, psi


def as_input_matrix(u: np.ndarray | Sequence[float], n_inputs: int) -> np.ndarray:
    """Return ``u`` as a finite float array of shape (N, n_inputs), or raise :class:`SignalError`."""
    arr = np.asarray(u, dtype=float)
    if arr.ndim == 1 and n_inputs == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] != n_inputs or arr.shape[0] == 0:
        raise SignalError(f"input sequence has shape {np.shape(u)}; expected (N,) or (N, {n_inputs}) with N >= 1")
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:
        raise SignalError(f"input sequence is not finite at sample {bad[0]} (value {arr[bad[0]].tolist()})")
    return arr


def discretise(
    model: LinearGreyBoxModel, params: str | Sequence[str] | None = None, dt: float | None = None
) -> DiscreteSensitivityModel:
    """Zero-order-hold discretisation of the model and its sensitivity model at the operating point (eq. 6).

    ``dt`` (s): default the model's own sample time (:func:`sample_time`).
    """
    dt = sample_time(model, dt)
    names = _param_tuple(model, params)
    derivs = [model.state_space_derivative(name) for name in names]
    stacked = StateSpace(A=np.array([d.A for d in derivs]), B=np.array([d.B for d in derivs]),
                         C=np.array([d.C for d in derivs]), D=np.array([d.feedthrough() for d in derivs]))
    op = model.operating_point()
    return discretise_matrices(
        model.state_space(), stacked, names, dt,
        psi0=np.array([np.asarray(model.operating_point_sensitivity(p), dtype=float) for p in names]),
        theta=np.array([model.parameter(p) for p in names]), u0=op.u0, y0=op.y0,
    )


def discretise_matrices(
    ss: StateSpace, derivs: StateSpace, params: tuple[str, ...], dt: float, psi0: np.ndarray, theta: np.ndarray,
    u0: np.ndarray, y0: np.ndarray,
) -> DiscreteSensitivityModel:
    """Block exponential (eq. 6) of a model ``ss`` and its stacked parameter derivatives ``derivs`` (P, ..).

    ``expm([[A, 0, B], [A_th, A, B_th], [0, 0, 0]] dt)`` holds ``Ad`` and ``Bd`` in its first block row and
    ``Ad_th`` and ``Bd_th`` in its second, exactly; the P block exponentials are one ``scipy.linalg.expm`` call on
    their stack. Also used at every step of successive linearisation (:meth:`GreyBoxModel.linearise`). ``dt`` is a
    checked sample time (:func:`sample_time`).
    """
    n, m = ss.n_states, ss.n_inputs
    block = np.zeros((len(params), 2 * n + m, 2 * n + m))
    block[:, :n, :n] = ss.A
    block[:, :n, 2 * n :] = ss.B
    block[:, n : 2 * n, :n] = derivs.A
    block[:, n : 2 * n, n : 2 * n] = ss.A
    block[:, n : 2 * n, 2 * n :] = derivs.B
    import scipy.linalg  # lazy: scipy.linalg is not needed to read and check a study file

    e = scipy.linalg.expm(block * dt)
    p = ss.n_outputs
    return DiscreteSensitivityModel(
        params=params, dt=float(dt), Ad=e[-1, :n, :n], Bd=e[-1, :n, 2 * n :], C=ss.C,
        Ad_th=np.ascontiguousarray(e[:, n : 2 * n, :n]), Bd_th=np.ascontiguousarray(e[:, n : 2 * n, 2 * n :]),
        C_th=np.asarray(derivs.C, dtype=float), psi0=np.asarray(psi0, dtype=float),
        theta=np.asarray(theta, dtype=float), u0=np.asarray(u0, dtype=float), y0=np.asarray(y0, dtype=float),
        D=np.asarray(ss.feedthrough(), dtype=float).reshape(p, m),
        D_th=np.asarray(derivs.feedthrough(), dtype=float).reshape(len(params), p, m),
    )


def output_sensitivities(
    model: LinearGreyBoxModel, u: np.ndarray | Sequence[float], params: str | Sequence[str] | None = None,
    dt: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Outputs (N, p) and total output sensitivities (N, P, p) of an experiment from the model's start.

    ``dt`` (s): default the model's own sample time (:func:`sample_time`).

    Linear models: the exact ZOH sensitivity model (eqs. 6-7). Nonlinear models: the nonlinear equations, with
    the sensitivities propagated through the integrator (:meth:`GreyBoxModel.simulate`).
    """
    names = _param_tuple(model, params)
    dt = sample_time(model, dt)
    if getattr(model, "is_nonlinear", False):
        u_arr = as_input_matrix(u, model.operating_point().u0.size)
        y, psi, _ = model.simulate(u_arr, dt)
        index = [model.param_names.index(p) for p in names]
        return y, psi[:, index]
    return discretise(model, names, dt).simulate(np.asarray(u, dtype=float))


def noise_whitener(sigma: float | Sequence[float] | np.ndarray, n_outputs: int) -> np.ndarray:
    """``S^-1`` with ``S S' = Sigma`` for a noise standard deviation (scalar), one per output, or a covariance.

    The Fisher-information matrix of eq. (5) generalises to ``sum_k Psi_k' Sigma^-1 Psi_k = sum_k |S^-1 Psi_k|^2``.
    """
    arr = np.asarray(sigma, dtype=float)
    if arr.ndim == 0 or arr.shape == (n_outputs,):
        std = np.full(n_outputs, float(arr)) if arr.ndim == 0 else arr
        if not np.all(np.isfinite(std)) or np.any(std <= 0):
            raise SignalError(f"noise standard deviation sigma = {sigma!r} must be positive")
        return np.diag(1.0 / std)
    if arr.shape != (n_outputs, n_outputs) or not np.allclose(arr, arr.T):
        raise SignalError(f"sigma has shape {arr.shape}: give a scalar, {n_outputs} standard deviations or a "
                          f"symmetric {n_outputs}x{n_outputs} covariance matrix")
    try:
        return np.linalg.inv(np.linalg.cholesky(arr))
    except np.linalg.LinAlgError:
        raise SignalError("the noise covariance sigma is not positive definite") from None


def fisher_information(
    model: LinearGreyBoxModel,
    u: np.ndarray | Sequence[float],
    param: str | Sequence[str],
    sigma: float | Sequence[float] | np.ndarray = 1.0,
    relative: bool = False,
    dt: float | None = None,
) -> float | np.ndarray:
    """Sampled Fisher information of an experiment started at the model's start (eq. 5).

    ``FIM = sum_{k=1..N} Psi_k' Sigma^-1 Psi_k`` with ``Psi_k`` (p, P) the total output sensitivities
    ``dy_k/dtheta`` after input ``u_{k-1}``; for one output and one parameter ``sum psi_k**2 / sigma**2``.

    Parameters
    ----------
    model
        The plant model at the parameter values where the information is evaluated (linear or nonlinear).
    u
        Absolute input sequence, one value (or row of m values) per sample.
    param
        One parameter name (returns a float) or several (returns the (P, P) matrix).
    sigma
        Output noise: a standard deviation for every output, one per output, or the (p, p) covariance, in output
        units (Pa for the cathode).
    relative
        If true, the information of ``log theta``: ``theta_i theta_j FIM_ij``.
    dt
        Sample time; default the model's own (``model.info.sample_time_s``), else required.
    """
    _, psi = output_sensitivities(model, u, param, dt)
    theta = np.array([model.parameter(p) for p in _param_tuple(model, param)]) if relative else None
    fim = information_matrix(psi, sigma, theta)
    return float(fim[0, 0]) if isinstance(param, str) else fim


def information_matrix(psi: np.ndarray, sigma: float | Sequence[float] | np.ndarray = 1.0,
                       theta: np.ndarray | None = None) -> np.ndarray:
    """``FIM = sum_k Psi_k' Sigma^-1 Psi_k`` (eq. 5) from total output sensitivities ``psi`` (N, P, p); with
    ``theta`` the relative information ``theta_i theta_j FIM_ij`` (of ``log theta``)."""
    white = np.einsum("ab,kib->kia", noise_whitener(sigma, psi.shape[2]), psi)
    fim = np.einsum("kio,kjo->ij", white, white)
    return fim if theta is None else fim * np.outer(theta, theta)


@dataclass(frozen=True)
class AugmentedModel:
    """Incremental augmented model of eq. (18) for the parameters ``params``.

    State ``[dx (n), dxi_1..dxi_P (P n), y~ (p), psi~_1..psi~_P (P p)]``; input ``du`` (m); output
    ``[y~, psi~] + c_psi psi_0`` (eq. 18b).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    c_psi: np.ndarray
    n_outputs: int
    n_params: int

    @classmethod
    def from_discrete(cls, disc: DiscreteSensitivityModel) -> AugmentedModel:
        """The matrices of eq. (18) from the discrete sensitivity model: ``dx`` and ``dxi_i`` by eqs. (7a, 7c), ``y~``
        and ``psi~_i`` integrate ``C dx`` and ``c_m,th,i dx + C dxi_i`` (eqs. 7b, 7d); the per-parameter products are
        stacked matrix products (each slice the product on its own)."""
        n, m, p, n_p = disc.n_states, disc.n_inputs, disc.n_outputs, len(disc.params)
        nx = n + n_p * n + p + n_p * p
        a = np.zeros((nx, nx))
        b = np.zeros((nx, m))
        ix = slice(0, n)
        ixi = slice(n, n + n_p * n)  # every dxi_i, parameter-major
        iy = slice(n + n_p * n, n + n_p * n + p)
        ipsi = slice(n + n_p * n + p, nx)  # every psi~_i, parameter-major
        c_ad, c_bd = disc.C @ disc.Ad, disc.C @ disc.Bd + disc.D  # dy_(k+1) = C dx_(k+1) + D du_k
        a[ix, ix] = disc.Ad
        b[ix] = disc.Bd
        a[iy, ix] = c_ad
        b[iy] = c_bd
        a[ixi, ix] = disc.Ad_th.reshape(n_p * n, n)
        b[ixi] = disc.Bd_th.reshape(n_p * n, m)
        a[ipsi, ix] = (disc.C_th @ disc.Ad + disc.C @ disc.Ad_th).reshape(n_p * p, n)
        b[ipsi] = (disc.C_th @ disc.Bd + disc.C @ disc.Bd_th + disc.D_th).reshape(n_p * p, m)
        for i in range(n_p):
            rows_xi, rows_psi = slice(n + i * n, n + (i + 1) * n), slice(ipsi.start + i * p, ipsi.start + (i + 1) * p)
            a[rows_xi, rows_xi] = disc.Ad
            a[rows_psi, rows_xi] = c_ad
        outputs = np.arange(n + n_p * n, nx)
        a[outputs, outputs] = 1.0  # y~ and every psi~_i carry their current value (the identity blocks)
        c = np.zeros((p + n_p * p, nx))
        c[:, n + n_p * n :] = np.eye(p + n_p * p)
        c_psi = np.concatenate([np.zeros(p), disc.psi0.reshape(-1)])
        return cls(A=a, B=b, C=c, c_psi=c_psi, n_outputs=p, n_params=n_p)

    def state(
        self, dx: np.ndarray, dxi: np.ndarray, y_dev: np.ndarray, psi_dev: np.ndarray
    ) -> np.ndarray:
        """Stack ``[dx, dxi, y~, psi~]``; ``dxi`` (P, n) and ``psi_dev`` (P, p) are per parameter."""
        return np.concatenate((dx, dxi, y_dev, psi_dev), axis=None)


@dataclass(frozen=True)
class Predictions:
    """Condensed predictions ``Y = F x + Phi dU + offset`` over ``horizon`` steps (eqs. 19-20).

    ``Y`` stacks the outputs ``[y~, psi_1, .., psi_P]`` of steps ``k+1 .. k+N``; ``offset`` is ``c_psi psi_0``
    repeated (eq. 20b), so the sensitivity rows of ``Y`` are total sensitivities.
    """

    F: np.ndarray
    Phi: np.ndarray
    offset: np.ndarray
    horizon: int
    n_outputs: int
    n_params: int

    def rows(self, block: int) -> np.ndarray:
        """Row indices in ``Y`` of output block ``block`` (0: pressure, 1 + i: sensitivity to parameter i)."""
        width = self.n_outputs
        per_step = width * (1 + self.n_params)
        start = block * width
        return (np.arange(self.horizon)[:, None] * per_step + start + np.arange(width)[None, :]).ravel()


def condense(aug: AugmentedModel, horizon: int) -> Predictions:
    """``F = [C A; C A^2; ..]``, ``Phi`` block lower Toeplitz with ``C A^(i-j) B`` (eq. 13 for the model of eq. 18)."""
    if horizon < 1:
        raise SignalError(f"prediction horizon N = {horizon} must be at least 1")
    q, m = aug.C.shape[0], aug.B.shape[1]
    f = np.empty((horizon * q, aug.A.shape[0]))
    markov = np.empty((horizon, q, m))
    power = np.eye(aug.A.shape[0])
    c_power = aug.C @ power  # C A^i
    for i in range(horizon):
        markov[i] = c_power @ aug.B
        power = aug.A @ power
        c_power = aug.C @ power
        f[i * q : (i + 1) * q] = c_power
    phi = np.zeros((horizon, q, horizon, m))  # block (i, j) holds C A^(i-j) B for i >= j
    for i in range(horizon):
        phi[i, :, : i + 1] = markov[i::-1].transpose(1, 0, 2)
    phi = phi.reshape(horizon * q, horizon * m)
    return Predictions(
        F=f, Phi=phi, offset=np.tile(aug.c_psi, horizon), horizon=horizon, n_outputs=aug.n_outputs,
        n_params=aug.n_params,
    )


def _param_tuple(model: LinearGreyBoxModel, params: str | Sequence[str] | None) -> tuple[str, ...]:
    names = model.param_names if params is None else ((params,) if isinstance(params, str) else tuple(params))
    if not names:
        raise SignalError("no parameter given: name at least one of " + ", ".join(model.param_names))
    for name in names:
        if name not in model.param_names:
            raise SignalError(f"unknown parameter {name!r}; the model's parameters are {list(model.param_names)}")
    return names
