"""Convolution form of the output and sensitivity model: ``y = y0 + h * u~`` and ``psi = psi0 + g * u~``.

For fixed parameters the sensitivity model of eqs. (7a)-(7d) is a linear time-invariant system in the input
deviation ``u~_k = u_k - u0`` with state ``z = [x, xi_1, .., xi_P]``:

    z+ = A_z z + B_z u~,   A_z = [[Ad, 0], [Ad_th_i, Ad]],   B_z = [Bd; Bd_th_i]            (eqs. 7a, 7c)
    [y~; psi_i - psi0_i] = C_z z + D_z u~,   C_z = [[C, 0], [C_th_i, C]],   D_z = [D; D_th_i]      (eqs. 7b, 7d)

so sample ``k`` (after ``u_{k-1}`` was held) is ``y_k = y0 + sum_{j<k} H_{k-1-j} u~_j`` with Markov parameters
``H_0 = C_z B_z + D_z`` and ``H_i = C_z A_z^i B_z``: outputs and sensitivities are *affine* in the input sequence.
This module computes the Markov parameters (by doubling, :func:`impulse_responses`) and the responses of all
outputs and sensitivities in one zero-padded FFT convolution (:meth:`ImpulseResponses.respond`): the numbers of
:meth:`~doe_mpc_cvx.maths.sensitivity.DiscreteSensitivityModel.simulate` to rounding, for the many responses of the
identification (:mod:`doe_mpc_cvx.analysis.identify`); the information ceiling (:mod:`doe_mpc_cvx.analysis.ceiling`)
is built on the affine structure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SignalError
from .sensitivity import DiscreteSensitivityModel, as_input_matrix


@dataclass(frozen=True)
class ImpulseResponses:
    """Markov parameters of outputs and sensitivities over ``n`` samples.

    Attributes
    ----------
    markov
        ``[y; psi_1; ..; psi_P]`` channels by inputs by samples, shape (p (1 + P), m, n): ``markov[:, :, i]`` is
        ``H_i``, the response of sample ``k`` to ``u~_{k-1-i}`` (time last, the layout of the FFT in
        :meth:`respond`).
    y0, psi0, u0
        Operating point: outputs (p,), sensitivities (P, p) and inputs (m,).
    """

    markov: np.ndarray
    y0: np.ndarray
    psi0: np.ndarray
    u0: np.ndarray

    @property
    def h_y(self) -> np.ndarray:
        """``dy_{k}/du_{k-1-i}`` for ``i = 0 .. n-1``, shape (n, p, m)."""
        return self.markov[: self.y0.size].transpose(2, 0, 1)

    @property
    def h_psi(self) -> np.ndarray:
        """``dpsi_{k}/du_{k-1-i}``, shape (n, P, p, m): the sensitivity impulse response ``g`` of each parameter."""
        m = self.u0.size
        return self.markov[self.y0.size :].reshape(*self.psi0.shape, m, -1).transpose(3, 0, 1, 2)

    def respond(self, u: np.ndarray | InputTransform) -> tuple[np.ndarray, np.ndarray]:
        """Outputs (N, p) and sensitivities (N, P, p) for absolute inputs ``u_0 .. u_{N-1}``, ``N <= n``.

        Same convention as :meth:`DiscreteSensitivityModel.simulate`: sample ``k`` follows ``u_{k-1}``. ``u`` may
        be given as its :func:`input_transform` (the same numbers, for many responses to one input); it must be
        taken about this model's operating input ``u0``.
        """
        if not isinstance(u, InputTransform):
            u = input_transform(u, self.u0)
        elif not np.array_equal(u.u0, self.u0):
            raise SignalError(f"the input transform is about u0 = {u.u0.tolist()}, the model's u0 is "
                              f"{self.u0.tolist()}")
        n = u.n_samples
        if n > self.markov.shape[2]:
            raise SignalError(f"input has {n} samples; these impulse responses cover {self.markov.shape[2]}")
        import scipy.fft  # lazy: with scipy.special, a second of import; a study read from its cache convolves nothing

        # out_k = sum_{i<=k} H_i u~_{k-i}, all channels in one FFT: zero-padded, the circular convolution is linear
        spectrum = (scipy.fft.rfft(self.markov[:, :, :n], u.size) * u.spectrum).sum(axis=1)
        out = scipy.fft.irfft(spectrum, u.size)[:, :n].T
        p = self.y0.size
        return self.y0 + out[:, :p], self.psi0 + out[:, p:].reshape(n, *self.psi0.shape)


@dataclass(frozen=True)
class InputTransform:
    """The zero-padded real FFT of an input deviation ``u~ = u - u0``: the input's part of
    :meth:`ImpulseResponses.respond`'s convolution, computed once for an input that many responses share.

    Attributes
    ----------
    u0
        Operating input the deviation is taken about (m,).
    n_samples
        Length ``N`` of the input.
    spectrum
        ``rfft(u~, size)`` per input, shape (m, size // 2 + 1).
    size
        The transform length, at least ``2 N - 1``: a linear convolution, not a circular one.
    """

    u0: np.ndarray
    n_samples: int
    spectrum: np.ndarray
    size: int


def input_transform(u: np.ndarray, u0: np.ndarray) -> InputTransform:
    """:class:`InputTransform` of absolute inputs ``u`` (N,) or (N, m) about the operating input ``u0`` (m,)."""
    u0 = np.asarray(u0, dtype=float)
    u_dev = (as_input_matrix(u, u0.size) - u0).T
    n = u_dev.shape[1]
    import scipy.fft  # lazy: see ImpulseResponses.respond

    size = scipy.fft.next_fast_len(2 * n - 1, real=True)
    return InputTransform(u0, n, scipy.fft.rfft(u_dev, size), size)


def impulse_responses(disc: DiscreteSensitivityModel, n: int) -> ImpulseResponses:
    """Markov parameters ``H_i = C_z A_z^i B_z``, ``i = 0 .. n-1``, of the sensitivity model (module docstring).

    The columns ``A_z^i B_z`` are built by doubling, ``A_z^(j + 2^l) B_z = A_z^(2^l) (A_z^j B_z)`` for all
    ``j < 2^l`` in one matrix product.
    """
    if n < 1:
        raise SignalError(f"number of samples n = {n} must be at least 1")
    ns, m, p, n_par = disc.n_states, disc.n_inputs, disc.n_outputs, len(disc.params)
    nz = ns * (1 + n_par)
    a = np.zeros((nz, nz))
    b = np.zeros((nz, m))
    c = np.zeros((p * (1 + n_par), nz))
    a[:ns, :ns] = disc.Ad
    b[:ns] = disc.Bd
    c[:p, :ns] = disc.C
    for i in range(n_par):
        rows = slice(ns * (1 + i), ns * (2 + i))
        a[rows, :ns] = disc.Ad_th[i]
        a[rows, rows] = disc.Ad
        b[rows] = disc.Bd_th[i]
        out = slice(p * (1 + i), p * (2 + i))
        c[out, :ns] = disc.C_th[i]
        c[out, rows] = disc.C
    # [B_z, A_z B_z, A_z^2 B_z, ..]: block i holds the m columns of A_z^i B_z; filled in place, doubling `done`
    columns = np.empty((nz, m << max(0, n - 1).bit_length()))
    columns[:, :m] = b
    done, step = m, a
    while done < n * m:
        np.matmul(step, columns[:, :done], out=columns[:, done : 2 * done])
        done *= 2
        step = step @ step
    markov = (c @ columns[:, : n * m]).reshape(-1, n, m).transpose(0, 2, 1)  # (p (1 + P), m, n)
    markov[:, :, 0] += np.concatenate([disc.D[None], disc.D_th]).reshape(-1, m)  # the feedthrough of u_(k-1)
    return ImpulseResponses(
        markov=np.ascontiguousarray(markov),
        y0=np.asarray(disc.y0, dtype=float),
        psi0=np.asarray(disc.psi0, dtype=float).reshape(n_par, p),
        u0=np.asarray(disc.u0, dtype=float),
    )
