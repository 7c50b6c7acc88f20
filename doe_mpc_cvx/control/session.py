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

from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

import numpy as np

from ..errors import ControllerError, SignalError
from ..maths.sensitivity import output_sensitivities
from .estimator import OutputDisturbanceFilter, filter_for, noise_covariance
from .result import ClosedLoopResult
from .safety import LIMIT_RTOL
from .simulator import ModelSimulator, benchmark_reference, check_finite

if TYPE_CHECKING:
    from ..models import LinearGreyBoxModel
    from .controller import DoeMpc

#: Identical consecutive readings, while the input moves, that the result reports as a stuck sensor.
STUCK_SAMPLES = 20
#: ``retune(k, u_applied[:k], y[:k])`` before step ``k``: a new controller (same parameters and horizon) or None.
Retune = Callable[[int, np.ndarray, np.ndarray], "DoeMpc | None"]
#: How a session gets the state when the bench does not measure it (see :class:`ExperimentSession`).
Observer = Literal["auto", "kalman", "output"]
OBSERVERS: tuple[str, ...] = ("auto", "kalman", "output")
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
        if not isinstance(observer, OutputDisturbanceFilter) and observer not in OBSERVERS:
            raise ControllerError(f"observer = {observer!r}: use 'auto', 'kalman', 'output' or a KalmanFilter "
                                  "(ExtendedKalmanFilter for a nonlinear model)")
        if plan_from not in ("applied", "command"):
            raise ControllerError(f"plan_from = {plan_from!r}: use 'applied' or 'command'")
        self._plan_from = plan_from
        self._controller = controller
        self._observer = observer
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
        self._sim = ModelSimulator(controller.model, controller.params, dt)
        self._x = self._x_prev = self._sim.x.copy()
        self._xi = self._xi_prev = self._sim.xi.copy()
        self._psi = self._sim.psi(self._xi)  # the model copy's output sensitivities now (eq. 7d)
        model = controller.model
        u0 = model.operating_point().u0 if controller.nonlinear else controller.disc.u0
        self._u_cmd_prev = np.array(u0, dtype=float)
        self._input_range = _input_range(controller)
        _check_within_limits("the model's operating input u0", self._u_cmd_prev, self._input_range,
                             "the experiment starts there: give limits that contain it, or a model whose operating "
                             "point is within them")
        self._u_applied_prev = self._u_cmd_prev.copy()
        self._plan = np.zeros(controller.n_vars)
        n_p = len(controller.params)
        self._relative_information = np.zeros((n_p, n_p))
        self._information = np.zeros((n_p, n_p))
        self._u_cmd: list[np.ndarray] = []
        self._measured = _History(controller.n_inputs, controller.n_outputs)  # applied inputs, measured outputs
        self._slack: list[float] = []
        self._times: list[float] = []
        self._r: list[float] = []
        self._status: list[str] = []
        self._finished = False

    # --- what the experiment has so far -------------------------------------------------------------------------
    @property
    def controller(self) -> DoeMpc:
        """The controller in charge (the latest one after a retune)."""
        return self._controller

    @property
    def k(self) -> int:
        """Number of commands given so far (the index of the next one)."""
        return len(self._u_cmd)

    @property
    def information(self) -> np.ndarray:
        """Fisher-information matrix (P, P) of the samples measured so far (eq. 5), from the controller's model
        driven by the applied input, with ``sigma = 1`` output unit (the convention of
        :attr:`ClosedLoopResult.fim <doe_mpc_cvx.control.result.ClosedLoopResult.fim>`)."""
        return self._information.copy()

    @property
    def plan(self) -> np.ndarray:
        """The latest plan of input increments (N m, step-major) the last command was taken from."""
        return self._plan.copy()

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
        """
        if self._finished:
            raise SignalError("the session is finished; start a new one with ctrl.start(...)")
        if self.k >= self.n_steps:
            raise SignalError(f"the session has given its n_steps = {self.n_steps} commands: call finish(y) and "
                              "result(), or start it with a larger n_steps")
        y_meas, x_meas = self._measurement(y_measured, x_measured)
        applied = self._applied(u_applied) if self.k > 0 else None
        saved = self._checkpoint()
        try:
            return self._advance(y_meas, x_meas, applied)
        except BaseException:  # an error or an interrupt mid-step books nothing: the step can be called again
            self._rollback(saved)
            raise

    def _advance(self, y_meas: np.ndarray, x_meas: np.ndarray | None, applied: np.ndarray | None
                 ) -> float | np.ndarray:
        """:meth:`step` after its arguments were checked: book the interval, retune, solve, record the command."""
        x, y = self._estimate(y_meas, x_meas, applied)
        if applied is not None:
            self._book(applied, y_meas)
            self._x_prev, self._x = self._x, x
        else:  # the experiment starts at the first measured state, at rest unless the model's start is given
            drift, drift_xi = self._sim.start_increment()
            self._x, self._x_prev = x, x - drift
            self._xi_prev = self._xi - drift_xi
        k = self.k
        if self._retune is not None:
            new = self._retune(k, self._measured.inputs, self._measured.outputs)
            if new is not None:
                self.replace_controller(new)
        if self._controller.model is not self._sim.model:  # ctrl.retarget(...) between two steps: as a retune
            self.replace_controller(self._controller)
        ctrl, m = self._controller, self._controller.n_inputs
        psi_now = self._psi
        if ctrl.nonlinear:
            ctrl.linearise(x, self._u_applied_prev, self._xi, psi_now)
            state = ctrl.augmented.state(x - self._x_prev, self._xi - self._xi_prev, np.zeros(ctrl.n_outputs),
                                         np.zeros(psi_now.shape))
        else:
            sens = ctrl.disc
            state = ctrl.augmented.state(x - self._x_prev, self._xi - self._xi_prev, y - sens.y0,
                                         psi_now - sens.psi0)
        shifted = np.append(self._plan[m:], np.zeros(m))
        u_prev = applied if applied is not None and self._plan_from == "applied" else self._u_cmd_prev
        result = ctrl.solve(state, u_prev, self._reference_rows(k, k + ctrl.horizon),
                            information=self._relative_information, plan=shifted)
        self._plan = result.du_plan if result.ok else ctrl.fallback(self._plan, u_prev)
        self._status.append(str(result.status))
        self._slack.append(result.slack_max if result.ok else np.nan)
        self._times.append(result.solve_time_s)
        self._r.append(ctrl.r)
        u_min, u_max, du_max, _, _ = self._input_range
        # the plan keeps the limits to the solver's round-off (the limit guard's tolerance); the command keeps them
        # exactly, so that a bench's own strict interlock never sees u_max + 1e-15
        u_cmd = np.clip(u_prev + np.clip(self._plan[:m], -du_max, du_max), u_min, u_max)
        self._u_cmd.append(u_cmd)
        self._u_cmd_prev = u_cmd
        return self._as_command(u_cmd)

    def finish(self, y_measured: float | np.ndarray, x_measured: np.ndarray | None = None,
               u_applied: float | np.ndarray | None = None) -> None:
        """Book the last interval (its measured output and applied input, as in :meth:`step`) without a command."""
        if self._finished or self.k == 0:
            raise SignalError("finish() books the interval after the last command: call step() first, once")
        y, _ = self._measurement(y_measured, x_measured)
        self._book(self._applied(u_applied), y)
        self._finished = True

    def replace_controller(self, controller: DoeMpc) -> None:
        """Hand the experiment to another controller (same parameters and horizon, e.g. rebuilt on re-estimated
        parameters): its sensitivity-model copy and the information so far are replayed over the inputs applied so
        far (adaptive design)."""
        _check_replacement(self._controller, controller)
        sim = ModelSimulator(controller.model, controller.params, controller.dt)
        xi = xi_prev = sim.xi.copy()
        n_p = len(controller.params)
        relative, absolute = np.zeros((n_p, n_p)), np.zeros((n_p, n_p))
        for u_k in self._measured.input_rows:
            xi_prev, xi = xi, sim.step_sensitivity(u_k)
            psi = sim.psi(xi)
            relative = relative + controller.information_increment(psi)
            absolute = absolute + psi @ psi.T
        self._controller = controller
        self._input_range = _input_range(controller)
        self._sim, self._xi, self._xi_prev = sim, xi, xi_prev
        self._psi = sim.psi(xi)
        self._relative_information, self._information = relative, absolute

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
        n = self._measured.n
        if n == 0:
            raise SignalError("no interval has been measured yet: call step() and then step() or finish() with the "
                              "output after the command")
        ctrl = self._controller
        plant = plant or ctrl.model
        m, p, params = ctrl.n_inputs, ctrl.n_outputs, ctrl.params
        u_cmd, u_app, y = np.array(self._u_cmd[:n]), self._measured.input_rows.copy(), self._measured.output_rows.copy()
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
            slack_kpa=np.array(self._slack[:n]),
            solve_times_s=np.array(self._times[:n]),
            status=tuple(self._status[:n]),
            fisher=float(fim[0, 0]) if len(params) == 1 else None,
            disturbance=disturbance,
            disturbance_t=disturbance_t,
            theta=tuple(float(plant.parameter(name)) for name in params),
            plant=plant,
            limits=ctrl.limits,
            fim=fim,
            r=np.array(self._r[:n]),
            warnings=self._measurement_warnings(),
        )

    def _measurement_warnings(self) -> tuple[str, ...]:
        """One line per suspicious stretch of the measurements: the filter's rejected readings, and each run of at
        least :data:`STUCK_SAMPLES` identical readings of an output during which the applied input moved (a stuck
        sensor, which the filter cannot reject: it tells the filter that nothing happens)."""
        notes = []
        observer = self._observer
        if isinstance(observer, OutputDisturbanceFilter) and observer.rejected:
            notes.append(f"{observer.rejected} readings failed the filter's innovation test and were not used "
                         f"({observer.resets} runs of them taken as a real change of the output)")
        u, y = self._measured.input_rows, self._measured.output_rows
        same = np.all(y[1:] == y[:-1], axis=1)  # reading k + 1 equals reading k
        moved = np.any(u[1:] != u[:-1], axis=1)
        start = 0
        for k in range(same.size + 1):
            if k < same.size and same[k]:
                continue
            if k - start + 1 >= STUCK_SAMPLES and moved[start:k].any():
                notes.append(f"the outputs read {y[start].tolist()} for {k - start + 1} samples from sample "
                             f"{start + 1} (t = {(start + 1) * self._controller.dt:g}) while the input moved: a stuck "
                             "sensor? The design and its information assume the readings are real")
            start = k + 1
        return tuple(notes)

    # --- helpers ------------------------------------------------------------------------------------------------
    def _reference_rows(self, start: int, stop: int) -> np.ndarray:
        """Reference rows ``start .. stop-1``, the last row held beyond the given reference."""
        if stop <= self._ref.shape[0]:
            return self._ref[start:stop]
        return self._ref[np.minimum(np.arange(start, stop), self._ref.shape[0] - 1)]

    #: What a step replaces (arrays are replaced, never written in place) and the record lists it appends to.
    _STEP_STATE = ("_x", "_x_prev", "_xi", "_xi_prev", "_psi", "_relative_information", "_information",
                   "_u_applied_prev", "_plan", "_u_cmd_prev", "_controller", "_input_range", "_sim", "_observer")
    _RECORD = ("_status", "_slack", "_times", "_r", "_u_cmd")

    def _checkpoint(self) -> tuple:
        """What a step changes: :data:`_STEP_STATE`, the record lists' lengths and the number of measured
        intervals, and the attributes of the two objects a step updates (the sensitivity-model copy, a Kalman
        filter); :meth:`_rollback` puts them back."""
        return (tuple(getattr(self, name) for name in self._STEP_STATE),
                tuple(len(getattr(self, name)) for name in self._RECORD), self._measured.n,
                dict(vars(self._sim)),
                dict(vars(self._observer)) if isinstance(self._observer, OutputDisturbanceFilter) else None)

    def _rollback(self, saved: tuple) -> None:
        state, lengths, measured, sim, observer = saved
        for name, value in zip(self._STEP_STATE, state, strict=True):
            setattr(self, name, value)
        for name, length in zip(self._RECORD, lengths, strict=True):
            del getattr(self, name)[length:]
        self._measured.n = measured
        vars(self._sim).update(sim)
        if observer is not None:
            vars(self._observer).update(observer)

    def _measurement(self, y_measured: float | np.ndarray, x_measured: np.ndarray | None
                     ) -> tuple[np.ndarray, np.ndarray | None]:
        ctrl, sample = self._controller, self.k
        y = _real_values(y_measured, "y_measured")
        if y.shape != (ctrl.n_outputs,):
            raise SignalError(f"y_measured has shape {np.shape(y_measured)}; give one value per output "
                              f"({ctrl.n_outputs})")
        check_finite("measured output", y[None], ctrl.dt, sample)
        if x_measured is None:
            return y, None
        x = _real_values(x_measured, "x_measured")
        if x.shape != self._x.shape:
            raise SignalError(f"x_measured has shape {np.shape(x_measured)}; the model has {self._x.size} states")
        check_finite("measured state", x[None], ctrl.dt, sample)
        return y, x

    def _estimate(self, y: np.ndarray, x_measured: np.ndarray | None, applied: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The state and output the MPC starts from: measured, recovered from the outputs, or filtered."""
        if x_measured is not None:
            return x_measured, y
        ctrl = self._controller
        c = ctrl.disc.C
        invertible = not ctrl.nonlinear and c.shape[0] == c.shape[1] and np.linalg.cond(c) < 1e12
        if self._observer == "output" or (self._observer == "auto" and invertible):
            if not invertible:
                raise ControllerError("this model's state cannot be recovered from its outputs (a nonlinear model, "
                                      "or fewer outputs than states): pass x_measured to step(), or start the "
                                      "session with observer='kalman'")
            disc = ctrl.disc
            u_held = disc.u0 if applied is None else applied
            return self._sim.x0 + np.linalg.solve(c, y - disc.y0 - disc.D @ (u_held - disc.u0)), y
        if not isinstance(self._observer, OutputDisturbanceFilter):
            noise = ctrl.sigma if self._measurement_noise is None else self._measurement_noise
            self._observer = filter_for(ctrl, noise_covariance(noise, ctrl.n_outputs, "measurement_noise"))
        return self._observer.update(applied, y)

    @property
    def observer(self) -> OutputDisturbanceFilter | str:
        """The state observer: the session's Kalman filter once it runs, else the option given."""
        return self._observer

    def _applied(self, u_applied: float | np.ndarray | None) -> np.ndarray:
        if u_applied is None:
            return self._u_cmd_prev.copy()
        ctrl = self._controller
        u = _real_values(u_applied, "u_applied")
        if u.shape != (ctrl.n_inputs,):
            raise SignalError(f"u_applied has shape {np.shape(u_applied)}; give one value per input ({ctrl.n_inputs})")
        check_finite("applied input", u[None], ctrl.dt, self.k - 1)
        _check_within_limits(f"u_applied at sample {self.k - 1}", u, self._input_range,
                             "no next command could then keep both the amplitude and the rate limit: bring the "
                             "bench back within its limits (or widen them) and call step() again")
        return u

    def _book(self, u_applied: np.ndarray, y: np.ndarray) -> None:
        """The interval that just ended: applied input, output after it, and the sensitivity copy (eqs. 7a, 7c)."""
        self._measured.append(u_applied, y)
        self._xi_prev = self._xi
        self._xi = self._sim.step_sensitivity(u_applied)
        psi = self._psi = self._sim.psi(self._xi)
        self._relative_information = self._relative_information + self._controller.information_increment(psi)
        self._information = self._information + psi @ psi.T
        self._u_applied_prev = u_applied

    def _as_command(self, u: np.ndarray) -> float | np.ndarray:
        return float(u[0]) if u.size == 1 else u.copy()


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


class _History:
    """The applied inputs and measured outputs of the intervals booked so far: the first :attr:`n` rows of arrays
    that double when full (appending is amortised constant time, and nothing is allocated for samples not yet
    measured). Rows below :attr:`n` are never written again, so a view handed out stays valid."""

    def __init__(self, n_inputs: int, n_outputs: int) -> None:
        self.n = 0
        self._u = np.empty((64, n_inputs))
        self._y = np.empty((64, n_outputs))

    def append(self, u_applied: np.ndarray, y: np.ndarray) -> None:
        if self.n == self._u.shape[0]:
            self._u = np.concatenate([self._u, np.empty_like(self._u)])
            self._y = np.concatenate([self._y, np.empty_like(self._y)])
        self._u[self.n], self._y[self.n] = u_applied, y
        self.n += 1

    @property
    def input_rows(self) -> np.ndarray:
        """(n, m): one applied input per booked interval."""
        return self._u[: self.n]

    @property
    def output_rows(self) -> np.ndarray:
        """(n, p): the output measured after each booked interval."""
        return self._y[: self.n]

    @property
    def inputs(self) -> np.ndarray:
        """The applied inputs as the retune hook gets them (see :func:`_view`)."""
        return _view(self.input_rows)

    @property
    def outputs(self) -> np.ndarray:
        """The measured outputs as the retune hook gets them (see :func:`_view`)."""
        return _view(self.output_rows)


def _view(rows: np.ndarray) -> np.ndarray:
    """Rows as (k, width), one-dimensional for one channel as in :class:`ClosedLoopResult`; read-only."""
    view = rows[:, 0] if rows.shape[1] == 1 else rows[:]
    view.flags.writeable = False
    return view


def _real_values(value: object, what: str) -> np.ndarray:
    """``value`` (a number or one per channel) as a new 1-D float array (the session keeps it); text, booleans,
    complex numbers and other objects are refused with :class:`SignalError`."""
    arr = np.asarray(value) if not isinstance(value, str | bytes) else np.asarray(None)
    if arr.dtype.kind not in "iuf":
        raise SignalError(f"{what} = {value!r} is not real numbers: give a float, or one float per channel")
    return np.atleast_1d(arr.astype(float))  # a copy: a bench may reuse its buffer for the next reading


def _input_range(controller: DoeMpc) -> tuple[np.ndarray, ...]:
    """The controller's amplitude limits per input, the largest move per sample, and the amplitude limits widened
    by the limit guard's tolerance (:data:`~doe_mpc_cvx.control.safety.LIMIT_RTOL` of the range)."""
    u_min, u_max, du_dt_max = controller.limits.inputs(controller.n_inputs)
    tolerance = LIMIT_RTOL * np.where(np.isfinite(u_max - u_min), u_max - u_min, 1.0)
    return u_min, u_max, du_dt_max * controller.dt, u_min - tolerance, u_max + tolerance


def _check_within_limits(what: str, u: np.ndarray, limits: tuple[np.ndarray, ...], consequence: str) -> None:
    """Raise :class:`SignalError` where an input lies outside the amplitude ``limits`` (:func:`_input_range`)."""
    u_min, u_max, _, low, high = limits
    inside = (u >= low) & (u <= high)
    if not inside.all():
        j = int(np.flatnonzero(~inside)[0])
        raise SignalError(f"{what} = {u.tolist()} is outside the input limits: input {j + 1} must be within "
                          f"[{u_min[j]:.6g}, {u_max[j]:.6g}]; {consequence}")


def _check_replacement(old: DoeMpc, new: object) -> None:
    """A retune's controller must run the same experiment: parameters, horizon, sample time, channels, limits."""
    if not all(hasattr(new, name) for name in ("params", "horizon", "dt", "n_inputs", "n_outputs", "limits",
                                                "solve", "fallback")):
        raise SignalError(f"retune returned {new!r}: give a DoeMpc (or None to keep the current controller)")
    same = {"parameters": new.params == old.params, "horizon": new.horizon == old.horizon, "dt": new.dt == old.dt,
            "inputs": new.n_inputs == old.n_inputs, "outputs": new.n_outputs == old.n_outputs}
    if all(same.values()):
        limits = [(c.limits.inputs(c.n_inputs), c.limits.outputs(c.n_outputs)) for c in (old, new)]
        same["limits"] = all(np.array_equal(a, b) for a, b in zip((*limits[0][0], *limits[0][1]),
                                                               (*limits[1][0], *limits[1][1]), strict=True))
    differ = [name for name, ok in same.items() if not ok]
    if differ:
        raise SignalError(f"retune must return a controller of the same {', '.join(differ)} as the session's "
                          f"(parameters {old.params}, horizon {old.horizon}, dt {old.dt:g} s, the same limits)")
