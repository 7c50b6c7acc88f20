"""The online experiment: one DOE MPC step per sample, for a real test bench and for the simulation alike.

An :class:`ExperimentSession` (from :meth:`DoeMpc.start <doe_mpc_cvx.control.controller.DoeMpc.start>`) holds everything
the experiment needs between two samples: the last measured state, the controller's own sensitivity-model copy driven
by the input actually applied (eqs. 7a, 7c), the information collected so far (eq. 5), the previous plan shifted
by one step (where the criterion is linearised) and its fallback move. A bench loop is::

    session = ctrl.start(reference, n_steps=1560)
    y = bench.read()                        # the output at t = 0 (the model's start)
    for k in range(1560):
        u = session.step(y)                 # command for [k dt, (k+1) dt), within the hard input limits
        bench.apply(u)
        wait_for_next_sample()
        y = bench.read()
    session.finish(y)                       # the output after the last command
    res = session.result()                  # the ClosedLoopResult a simulation returns

``step(y_measured, x_measured=None, u_applied=None)`` first books the interval that just ended: ``u_applied`` is
the input the bench actually held over it (default: the command this session gave, which is within the limits);
when the bench changed it (an interlock, a manual override, a saturation) pass what it really applied, so that the
sensitivities and the information follow the real experiment. The state is ``x_measured`` when the bench measures
it; without it, a linear model with as many outputs as states whose output matrix is invertible recovers it from
``y_measured`` (the cathode: pressure gives mass), and every other model is estimated from its outputs by a Kalman
filter (extended, on the model's own functions, for a nonlinear model) whose innovation test rejects absurd
readings (:mod:`~doe_mpc_cvx.control.estimator`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from copy import copy as shallow_copy
from typing import TYPE_CHECKING, Literal, NamedTuple, get_args

import numpy as np
from scipy.linalg.lapack import dgetrf, dgetrs

from ..errors import ControllerError, SignalError
from ..maths.sensitivity import output_sensitivities
from .criteria import lookup
from .estimator import OutputDisturbanceFilter, filter_for, noise_covariance
from .result import ClosedLoopResult
from .safety import LimitGuard
from .simulator import ModelSimulator, SensitivityCopy, benchmark_reference, check_finite

if TYPE_CHECKING:
    from ..models import LinearGreyBoxModel
    from .controller import DoeMpc

#: Identical consecutive readings, while the input moves, that the result reports as a stuck sensor.
STUCK_SAMPLES = 20
#: ``retune(k, u_applied[:k], y[:k])`` before step ``k``: a new controller (same parameters and horizon) or None.
Retune = Callable[[int, np.ndarray, np.ndarray], "DoeMpc | None"]
#: How a session gets the state when the bench does not measure it (see :class:`ExperimentSession`).
Observer = Literal["auto", "kalman", "output"]
#: Which input the next command is planned (and rate-limited) from (see :class:`ExperimentSession`).
PlanFrom = Literal["applied", "command"]


class ExperimentSession:
    """A running DOE-MPC experiment: call :meth:`step` once per sample, :meth:`finish` after the last one.

    Build it with :meth:`DoeMpc.start <doe_mpc_cvx.control.controller.DoeMpc.start>`. Sample ``k`` is at ``t = k dt``;
    the command returned by the ``k``-th call of :meth:`step` is held over ``[k dt, (k+1) dt)``.

    Parameters
    ----------
    controller
        A compiled :class:`~doe_mpc_cvx.control.controller.DoeMpc`; the session drives its own sensitivity-model copy of
        ``controller.model``.
    reference
        Absolute output reference for samples ``1 .. n_steps`` and the horizon's preview beyond (held at its last
        value where it ends), shape (N,) or (N, p); default (the cathode only): its benchmark's response.
    n_steps
        Number of commands the experiment gives; default the reference's length.
    retune
        Optional hook ``retune(k, u_applied[:k], y[:k])`` called before step ``k``; if it returns a controller (same
        parameters and horizon, e.g. rebuilt on re-estimated parameters), that controller takes over (see
        :meth:`replace_controller`).
    observer
        The state when :meth:`step` gets no ``x_measured``: ``"output"`` recovers it from the outputs (a model
        with as many outputs as states and an invertible output matrix), ``"kalman"`` estimates it with a
        :class:`~doe_mpc_cvx.control.estimator.KalmanFilter` on the controller's model with an integrated output
        disturbance (offset-free; also the better choice for noisy outputs), ``"auto"`` (default) the first when
        possible, else the second; or a :class:`~doe_mpc_cvx.control.estimator.KalmanFilter` of your own covariances.
    measurement_noise
        Output-noise covariance of the default filter (a standard deviation, one per output, or a covariance,
        in output units); default the controller's ``sigma``.
    plan_from
        ``"applied"`` (default): each command is planned, and rate-limited, from the input the bench reports it
        held (``u_applied``), so that after an override, a saturation or a missed deadline the actuator never
        moves faster than the rate limit. ``"command"``: from the session's previous command, for a difference
        that acts after the actuator, such as the unknown input disturbance of
        :func:`~doe_mpc_cvx.control.closed_loop.run_closed_loop`.
    """

    def __init__(self, controller: DoeMpc, reference: np.ndarray | None = None, n_steps: int | None = None,
                 retune: Retune | None = None, observer: Observer | OutputDisturbanceFilter = "auto",
                 measurement_noise: float | np.ndarray | None = None, plan_from: PlanFrom = "applied") -> None:
        if not isinstance(observer, OutputDisturbanceFilter) and observer not in get_args(Observer):
            raise ControllerError(f"observer = {observer!r}: use 'auto', 'kalman', 'output' or a KalmanFilter "
                                  "(ExtendedKalmanFilter for a nonlinear model)")
        if plan_from not in ("applied", "command"):
            raise ControllerError(f"plan_from = {plan_from!r}: use 'applied' or 'command'")
        self._plan_from = plan_from
        self._measurement_noise = measurement_noise
        dt, p = controller.dt, controller.n_outputs
        if reference is None:
            if p != 1:
                raise SignalError(f"the model has {p} outputs: give a reference of shape (N, {p})")
            reference = benchmark_reference(controller.model, dt)
        reference = _reference_matrix(reference, p)
        check_finite("reference", reference, dt)
        if n_steps is None:
            n = reference.shape[0]
        elif isinstance(n_steps, int | np.integer) and not isinstance(n_steps, bool) and n_steps >= 1:
            n = int(n_steps)
        else:
            raise SignalError(f"n_steps = {n_steps!r} must be an integer of at least 1 (or None: the reference's "
                              "length)")
        self.n_steps = n
        # the reference and its last value held for one horizon; later rows are the last one (_reference_rows)
        self._ref = np.concatenate([reference, np.repeat(reference[-1:], controller.horizon, axis=0)])
        if retune is not None and not callable(retune):
            raise ControllerError(f"retune = {retune!r} must be a function retune(k, u_applied, y) returning a "
                                  "controller or None")
        self._retune = retune
        model = controller.model
        u0 = np.array(model.operating_point().u0 if controller.nonlinear else controller.disc.u0, dtype=float)
        # the hard input limits: a retune's controller has the same (_check_replacement), so the guard stays
        self._limits = LimitGuard(controller.limits, controller.n_inputs, controller.dt)
        self._limits.check_input("the model's operating input u0", u0, "the experiment starts there: give limits "
                                 "that contain it, or a model whose operating point is within them")
        sim = ModelSimulator(model, controller.params, dt)
        copy = sim.start_copy()
        n_p, m = len(controller.params), controller.n_inputs
        self._state = _Sample(
            k=0, measured=0, controller=controller, sim=sim, copy=copy,
            xi_prev=copy.xi, x=copy.x, x_prev=copy.x, relative_information=np.zeros((n_p, n_p)),
            information=np.zeros((n_p, n_p)), u_cmd_prev=u0, plan=np.zeros(controller.n_vars),
            observer=shallow_copy(observer) if isinstance(observer, OutputDisturbanceFilter) else observer)
        # the record: rows at and beyond the committed counts are scratch a step writes before it commits
        self._u_cmd, self._u_applied = np.empty((n, m)), np.empty((n, m))
        self._y = np.empty((n, p))
        self._slack, self._times, self._r = np.empty(n), np.empty(n), np.empty(n)
        self._status = [""] * n
        self._output_factor: tuple[object, tuple[np.ndarray, np.ndarray] | None] = (None, None)
        self._no_move = np.zeros(m)  # the shifted plan's last step

    # --- what the experiment has so far -------------------------------------------------------------------------
    @property
    def controller(self) -> DoeMpc:
        """The controller in charge (the latest one after a retune)."""
        return self._state.controller

    @property
    def k(self) -> int:
        """Number of commands given so far (the index of the next one)."""
        return self._state.k

    @property
    def information(self) -> np.ndarray:
        """Fisher-information matrix (P, P) of the samples measured so far (eq. 5), from the controller's model
        driven by the applied input, with ``sigma = 1`` output unit (the convention of
        :attr:`ClosedLoopResult.fim <doe_mpc_cvx.control.result.ClosedLoopResult.fim>`)."""
        return self._state.information.copy()

    @property
    def plan(self) -> np.ndarray:
        """The latest plan of input increments (N m, step-major) the last command was taken from."""
        return self._state.plan.copy()

    @property
    def observer(self) -> OutputDisturbanceFilter | str:
        """The state observer: the session's Kalman filter once it runs (a copy of one given), else the option
        given."""
        return self._state.observer

    # --- one sample ---------------------------------------------------------------------------------------------
    def step(self, y_measured: float | np.ndarray, x_measured: np.ndarray | None = None,
             u_applied: float | np.ndarray | None = None) -> float | np.ndarray:
        """Book the interval that just ended and return the command for the next one.

        Parameters
        ----------
        y_measured
            The output measured now (absolute, one value per output): at the first call the steady operating
            point's, afterwards the output after the previous command.
        x_measured
            The measured state (absolute), if the bench measures it; see the module docstring otherwise.
        u_applied
            The input actually held over the interval that just ended, when it differs from the last command;
            ignored at the first call (the experiment starts at the operating point's input).

        Returns
        -------
        The absolute command (a float for one input, an array for several) within the hard amplitude and rate
        limits; after a failed solve the fallback move (the step's status says why).

        The step builds the session's next state and assigns it once, at its end: an error or an interrupt
        mid-step books nothing, and the step can be called again.
        """
        s = self._state
        if s.finished:
            raise SignalError("the session is finished; start a new one with ctrl.start(...)")
        if s.k >= self.n_steps:
            raise SignalError(f"the session has given its n_steps = {self.n_steps} commands: call finish(y) and "
                              "result(), or start it with a larger n_steps")
        y_meas, x_meas = self._measurement(s, y_measured, x_measured)
        applied = self._applied(s, u_applied) if s.k > 0 else None
        x, y, observer = self._estimate(s, y_meas, x_meas, applied)
        if applied is not None:
            s = self._booked(s, applied, y_meas, x=x, x_prev=s.x, observer=observer)
        else:  # the experiment starts at the first measured state, at rest unless the model's start is given
            drift, drift_xi = s.sim.start_increment()
            s = s._replace(x=x, x_prev=x - drift, xi_prev=s.copy.xi - drift_xi, observer=observer)
        k = s.k
        if self._retune is not None:
            new = self._retune(k, _view(self._u_applied[: s.measured]), _view(self._y[: s.measured]))
            if new is not None:
                s = self._replayed(s, new)
        if s.controller.model is not s.sim.model:  # ctrl.retarget(...) between two steps: as a retune
            s = self._replayed(s, s.controller)
        ctrl, m = s.controller, s.controller.n_inputs
        if ctrl.nonlinear:
            ctrl.linearise(x, s.copy.u, s.copy.xi, s.copy.psi)
            state = ctrl.augmented.state(x - s.x_prev, s.copy.xi - s.xi_prev, np.zeros(ctrl.n_outputs),
                                         np.zeros(s.copy.psi.shape))
        else:
            sens = ctrl.disc  # the augmented state [dx, dxi, y~, psi~] (AugmentedModel.state) in one subtraction
            state = (np.concatenate((x, s.copy.xi, y, s.copy.psi), axis=None)
                     - np.concatenate((s.x_prev, s.xi_prev, sens.y0, sens.psi0), axis=None))
        shifted = np.concatenate((s.plan[m:], self._no_move))
        u_prev = applied if applied is not None and self._plan_from == "applied" else s.u_cmd_prev
        result = ctrl.solve(state, u_prev, self._reference_rows(k, k + ctrl.horizon),
                            information=s.relative_information, plan=shifted)
        plan = result.du_plan if result.ok else ctrl.fallback(s.plan, u_prev)
        # the plan keeps the limits to the solver's round-off (the limit guard's tolerance); the command keeps them
        # exactly, so that a bench's own strict interlock never sees u_max + 1e-15
        u_cmd = self._limits.command(u_prev, plan[:m])
        self._u_cmd[k], self._status[k] = u_cmd, str(result.status)
        self._slack[k] = result.slack_max if result.ok else np.nan
        self._times[k], self._r[k] = result.solve_time_s, ctrl.r
        self._state = s._replace(k=k + 1, plan=plan, u_cmd_prev=u_cmd)
        return float(u_cmd[0]) if m == 1 else u_cmd.copy()

    def finish(self, y_measured: float | np.ndarray, x_measured: np.ndarray | None = None,
               u_applied: float | np.ndarray | None = None) -> None:
        """Book the last interval (its measured output and applied input, as in :meth:`step`) without a command."""
        s = self._state
        if s.finished or s.k == 0:
            raise SignalError("finish() books the interval after the last command: call step() first, once")
        y, _ = self._measurement(s, y_measured, x_measured)
        self._state = self._booked(s, self._applied(s, u_applied), y)

    def replace_controller(self, controller: DoeMpc) -> None:
        """Hand the experiment to another controller (same parameters and horizon, e.g. rebuilt on re-estimated
        parameters): its sensitivity-model copy and the information so far are replayed over the inputs applied so
        far (adaptive design)."""
        self._state = self._replayed(self._state, controller)

    def _replayed(self, s: _Sample, controller: DoeMpc) -> _Sample:
        """:meth:`replace_controller` as the next state, the session's own left as it is."""
        _check_replacement(s.controller, controller)
        sim = ModelSimulator(controller.model, controller.params, controller.dt)
        copy = sim.start_copy()
        xi_prev = copy.xi
        n_p = len(controller.params)
        relative, absolute = np.zeros((n_p, n_p)), np.zeros((n_p, n_p))
        for u_k in self._u_applied[: s.measured]:
            xi_prev, copy = copy.xi, sim.advance(copy, u_k)
            relative = relative + controller.information_increment(copy.psi)
            absolute = absolute + copy.psi @ copy.psi.T
        return s._replace(controller=controller, sim=sim, copy=copy, xi_prev=xi_prev, relative_information=relative,
                          information=absolute)

    # --- the record ---------------------------------------------------------------------------------------------
    def result(self, plant: LinearGreyBoxModel | None = None, disturbance: str = "none",
               disturbance_t: float | None = None) -> ClosedLoopResult:
        """The experiment so far as a :class:`~doe_mpc_cvx.control.result.ClosedLoopResult` (its measured intervals).

        Parameters
        ----------
        plant
            The model whose exact sensitivities along the applied input give the reported information; default the
            controller's model (on a bench the true plant is unknown: the current guess).
        disturbance, disturbance_t
            Description and time of a disturbance, for the record (a simulation's :class:`InputStep`).
        """
        s = self._state
        n = s.measured
        if n == 0:
            raise SignalError("no interval has been measured yet: call step() and then step() or finish() with the "
                              "output after the command")
        ctrl = s.controller
        plant = plant or ctrl.model
        m, p, params = ctrl.n_inputs, ctrl.n_outputs, ctrl.params
        u_cmd, u_app, y = self._u_cmd[:n].copy(), self._u_applied[:n].copy(), self._y[:n].copy()
        _, psi = output_sensitivities(plant, u_app if m > 1 else u_app[:, 0], params, ctrl.dt)
        fim = np.einsum("kio,kjo->ij", psi, psi)
        single = m == 1 and p == 1 and len(params) == 1
        return ClosedLoopResult(
            param=ctrl.param if isinstance(ctrl.param, str) else ",".join(params),
            dt=ctrl.dt,
            u_cmd=u_cmd[:, 0] if m == 1 else u_cmd,
            u=u_app[:, 0] if m == 1 else u_app,
            y=y[:, 0] if p == 1 else y,
            y_ref=self._reference_rows(0, n)[:, 0] if p == 1 else self._reference_rows(0, n),
            psi=psi[:, 0, 0] if single else psi,
            slack_kpa=self._slack[:n].copy(),
            solve_times_s=self._times[:n].copy(),
            status=tuple(self._status[:n]),
            fisher=float(fim[0, 0]) if len(params) == 1 else None,
            disturbance=disturbance,
            disturbance_t=disturbance_t,
            theta=tuple(float(plant.parameter(name)) for name in params),
            plant=plant,
            limits=ctrl.limits,
            fim=fim,
            r=self._r[:n].copy(),
            warnings=self._measurement_warnings(),
        )

    def _measurement_warnings(self) -> tuple[str, ...]:
        """One line per suspicious stretch of the measurements: the filter's rejected readings, and each run of at
        least :data:`STUCK_SAMPLES` identical readings of an output during which the applied input moved (a stuck
        sensor, which the filter cannot reject: it tells the filter that nothing happens)."""
        notes = []
        s = self._state
        observer = s.observer
        if isinstance(observer, OutputDisturbanceFilter) and observer.rejected:
            notes.append(f"{observer.rejected} readings failed the filter's innovation test and were not used "
                         f"({observer.resets} runs of them taken as a real change of the output)")
        u, y = self._u_applied[: s.measured], self._y[: s.measured]
        same = np.all(y[1:] == y[:-1], axis=1)  # reading k + 1 equals reading k
        moved = np.any(u[1:] != u[:-1], axis=1)
        start = 0
        for k in range(same.size + 1):
            if k < same.size and same[k]:
                continue
            if k - start + 1 >= STUCK_SAMPLES and moved[start:k].any():
                notes.append(f"the outputs read {y[start].tolist()} for {k - start + 1} samples from sample "
                             f"{start + 1} (t = {(start + 1) * s.controller.dt:g}) while the input moved: a stuck "
                             "sensor? The design and its information assume the readings are real")
            start = k + 1
        return tuple(notes)

    # --- helpers ------------------------------------------------------------------------------------------------
    def _reference_rows(self, start: int, stop: int) -> np.ndarray:
        """Reference rows ``start .. stop-1``, the last row held beyond the given reference."""
        if stop <= self._ref.shape[0]:
            return self._ref[start:stop]
        return self._ref[np.minimum(np.arange(start, stop), self._ref.shape[0] - 1)]

    def _measurement(self, s: _Sample, y_measured: float | np.ndarray, x_measured: np.ndarray | None
                     ) -> tuple[np.ndarray, np.ndarray | None]:
        ctrl = s.controller
        y = _reading(y_measured, "y_measured", ctrl.n_outputs, "give one value per output ({})", "measured output",
                     ctrl.dt, s.k)
        if x_measured is None:
            return y, None
        return y, _reading(x_measured, "x_measured", s.x.size, "the model has {} states", "measured state", ctrl.dt,
                           s.k)

    def _estimate(self, s: _Sample, y: np.ndarray, x_measured: np.ndarray | None, applied: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray, OutputDisturbanceFilter | str]:
        """The state and output the MPC starts from (measured, recovered from the outputs, or filtered) and the
        observer after this reading (a filter's next state is a new copy: the session's own is left as it is)."""
        observer = s.observer
        if x_measured is not None:
            return x_measured, y, observer
        ctrl = s.controller
        disc = ctrl.disc
        if self._output_factor[0] is not disc:  # once per model: C's condition and LU factors
            c = disc.C
            invertible = not ctrl.nonlinear and c.shape[0] == c.shape[1] and np.linalg.cond(c) < 1e12
            self._output_factor = disc, dgetrf(c)[:2] if invertible else None
        factor = self._output_factor[1]
        if observer == "output" or (observer == "auto" and factor is not None):
            if factor is None:
                raise ControllerError("this model's state cannot be recovered from its outputs (a nonlinear model, "
                                      "or fewer outputs than states): pass x_measured to step(), or start the "
                                      "session with observer='kalman'")
            u_held = disc.u0 if applied is None else applied  # C x = y - y0 - D du, as np.linalg.solve (gesv) does
            return s.sim.x0 + dgetrs(*factor, y - disc.y0 - disc.D @ (u_held - disc.u0))[0], y, observer
        if isinstance(observer, OutputDisturbanceFilter):
            observer = shallow_copy(observer)
        else:
            noise = ctrl.sigma if self._measurement_noise is None else self._measurement_noise
            observer = filter_for(ctrl, noise_covariance(noise, ctrl.n_outputs, "measurement_noise"))
        return *observer.update(applied, y), observer

    def _applied(self, s: _Sample, u_applied: float | np.ndarray | None) -> np.ndarray:
        if u_applied is None:
            return s.u_cmd_prev
        ctrl = s.controller
        u = _reading(u_applied, "u_applied", ctrl.n_inputs, "give one value per input ({})", "applied input", ctrl.dt,
                     s.k - 1)
        self._limits.check_input(f"u_applied at sample {s.k - 1}", u, "no next command could then keep both the "
                             "amplitude and the rate limit: bring the bench back within its limits (or widen them) "
                             "and call step() again")
        return u

    def _booked(self, s: _Sample, u_applied: np.ndarray, y: np.ndarray, **fields: object) -> _Sample:
        """The state with the interval that just ended booked, and ``fields`` replaced: its applied input and the
        output after it (record rows written, counted by the new state), the sensitivity copy advanced (eqs. 7a, 7c)
        and its information (eq. 5)."""
        n = s.measured
        self._u_applied[n], self._y[n] = u_applied, y
        copy = s.sim.advance(s.copy, u_applied)
        psi, relative = copy.psi, s.relative_information
        if lookup(s.controller.criterion).varies:  # only a criterion whose weight varies reads it
            relative = relative + s.controller.information_increment(psi)
        return s._replace(measured=n + 1, copy=copy, xi_prev=s.copy.xi, relative_information=relative,
                          information=s.information + psi @ psi.T, **fields)


class _Sample(NamedTuple):
    """What an :class:`ExperimentSession` carries from one sample to the next, replaced whole by each step.

    ``k`` commands given and ``measured`` intervals booked (the record's rows below them are final); the copy holds
    the input applied last (``copy.u``); ``xi_prev``: the copy's state sensitivities one sample earlier; the
    information so far, relative (what a criterion whose weight varies reads; zero under the others) and absolute;
    the observer (a filter is replaced by a new copy at each reading)."""

    k: int
    measured: int
    controller: DoeMpc
    sim: ModelSimulator
    copy: SensitivityCopy
    xi_prev: np.ndarray
    x: np.ndarray
    x_prev: np.ndarray
    relative_information: np.ndarray
    information: np.ndarray
    u_cmd_prev: np.ndarray
    plan: np.ndarray
    observer: OutputDisturbanceFilter | str

    @property
    def finished(self) -> bool:
        """``finish()`` booked the interval after the last command: as many intervals booked as commands given."""
        return self.measured == self.k > 0


def _reference_matrix(reference: np.ndarray, n_outputs: int) -> np.ndarray:
    """The absolute reference as (N, p) rows: shape (N,) or (N, 1) for one output, (N, p) for p outputs; any other
    shape raises :class:`SignalError` (a flat array is not taken apart into the outputs)."""
    arr = np.asarray(reference) if not isinstance(reference, str | bytes) else np.asarray(None)
    if arr.dtype.kind not in "iuf":
        raise SignalError(f"reference has values of type {arr.dtype}: give absolute output values (numbers), one "
                          "row per sample")
    arr = arr.astype(float)
    if arr.ndim == 1 and n_outputs == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] != n_outputs:
        expected = "(N,) or (N, 1)" if n_outputs == 1 else f"(N, {n_outputs}), one column per output"
        raise SignalError(f"reference has shape {arr.shape}; give {expected}")
    if arr.shape[0] == 0:
        raise SignalError("reference is empty; give one finite output value per sample")
    return arr


def _view(rows: np.ndarray) -> np.ndarray:
    """Rows as (k, width), one-dimensional for one channel as in :class:`ClosedLoopResult`; read-only."""
    view = rows[:, 0] if rows.shape[1] == 1 else rows[:]
    view.flags.writeable = False
    return view


def _reading(value: object, what: str, size: int, expected: str, quantity: str, dt: float, sample: int
             ) -> np.ndarray:
    """``value`` (a number or one per channel) as a new 1-D float array of ``size`` finite values (the session keeps
    it); text, booleans, complex numbers, another shape (``expected``: what to give, formatted with ``size``) and
    non-finite values (:func:`check_finite` of ``quantity`` at ``sample``) are refused with :class:`SignalError`."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (size,):
        arr = value.copy()  # the usual reading; a copy: a bench may reuse its buffer for the next one
    else:
        arr = np.asarray(value) if not isinstance(value, str | bytes) else np.asarray(None)
        if arr.dtype.kind not in "iuf":
            raise SignalError(f"{what} = {value!r} is not real numbers: give a float, or one float per channel")
        arr = np.array(arr, dtype=float, ndmin=1)
        if arr.shape != (size,):
            raise SignalError(f"{what} has shape {np.shape(value)}; {expected.format(size)}")
    if not math.isfinite(np.add.reduce(arr)):
        check_finite(quantity, arr[None], dt, sample)
    return arr


def _check_replacement(old: DoeMpc, new: object) -> None:
    """A retune's controller must run the same experiment: parameters, horizon, sample time, channels, limits."""
    if not all(hasattr(new, name) for name in ("params", "horizon", "dt", "n_inputs", "n_outputs", "limits",
                                                "solve", "fallback")):
        raise SignalError(f"retune returned {new!r}: give a DoeMpc (or None to keep the current controller)")
    same = {"parameters": new.params == old.params, "horizon": new.horizon == old.horizon, "dt": new.dt == old.dt,
            "inputs": new.n_inputs == old.n_inputs, "outputs": new.n_outputs == old.n_outputs}
    if all(same.values()):
        arrays = [(*c.limits.inputs(c.n_inputs), *c.limits.outputs(c.n_outputs)) for c in (old, new)]
        same["limits"] = all(map(np.array_equal, *arrays))
    differ = [name for name, ok in same.items() if not ok]
    if differ:
        raise SignalError(f"retune must return a controller of the same {', '.join(differ)} as the session's "
                          f"(parameters {old.params}, horizon {old.horizon}, dt {old.dt:g} s, the same limits)")
