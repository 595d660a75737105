"""The plants this package ships, declared once (:class:`sttcbf_gym.plant.Plant`).

* :func:`integrator` (relative degree 1): y_dot = u + w, x = y (the point mass).
* :func:`double_integrator` (relative degree 2): y_ddot = u + w, x = (y, y_dot) (the point
  mass of degree 2 and the UAV payload, feedback-linearized to it).
* :func:`omni_robot` (relative degree 1): x = (x1, x2, theta), u = (v1, v2, omega),
  y = (x1, x2), y_dot = R(theta) (v1, v2) + w, theta_dot = omega (paper, Sec. 4.1).

Each has a module-level compiled filter entry (cached on disk). These functions are the
plants' nominal motion; the environments integrate the same models with the disturbance.
They allocate nothing and are compiled without numba's reference counting (``_nrt=False``,
element loops instead of slice copies): the core calls them for every row and candidate,
and each call would otherwise incref and decref every array argument. A user's plant may do
the same; it is a matter of speed only.
The entries inline the shield core (:mod:`sttcbf_gym.shield_core`, :mod:`sttcbf_gym.braking`);
numba's on-disk cache checks only this file's time stamp, so a checkout that changes the core
must also change this file (or clear ``__pycache__``) for the entries to be compiled again.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from sttcbf_gym.plant import Plant
from sttcbf_gym.shield_core import filter_rows

__all__ = ["double_integrator", "integrator", "omni_robot"]

F1 = NDArray[np.float64]  # (annotations only: numba types the arguments at the call)
F2 = NDArray[np.float64]


# -- y_dot = u + w ---------------------------------------------------------------------------
@njit(cache=True, nogil=True, _nrt=False)
def integrator_dynamics(x: F1, p: F1, f: F1, g: F2) -> None:
    for i in range(x.size):
        f[i] = 0.0
        for j in range(x.size):
            g[i, j] = 1.0 if i == j else 0.0


@njit(cache=True, nogil=True, _nrt=False)
def integrator_output(x: F1, p: F1, y: F1, ydot: F1) -> None:
    for i in range(x.size):
        y[i] = x[i]


@njit(cache=True, nogil=True, _nrt=False)
def integrator_predict(x: F1, p: F1, u: F1, dt: float, taus: F1, Y: F2, V: F1, A: F1) -> bool:
    """y + tau u (a straight line: |y_dot| = |u|, y_ddot = 0)."""
    for k in range(taus.size):
        for i in range(x.size):
            Y[k, i] = x[i] + taus[k] * u[i]
    for i in range(x.size):
        V[i] = abs(u[i])
        A[i] = 0.0
    return True


@njit(cache=True, nogil=True)
def integrator_filter(rows, X, P, rowf, UR, UP, slot, tubes, wf, wi, U, outf,
                      outi):  # type: ignore[no-untyped-def]  # fmt: skip
    filter_rows(integrator_dynamics, integrator_output, integrator_predict,
                rows, X, P, rowf, UR, UP, slot, tubes, wf, wi, U, outf, outi)  # fmt: skip


def integrator(n: int, u_max: float) -> Plant:
    """y_dot = u + w in R^n with |u_i| <= u_max: every velocity |v|_2 <= u_max is an input."""
    return Plant("integrator", n, n, 1, n, integrator_dynamics, integrator_output,
                 integrator_predict, velocity_authority=float(u_max),
                 entry=integrator_filter)  # fmt: skip


# -- y_ddot = u + w --------------------------------------------------------------------------
@njit(cache=True, nogil=True, _nrt=False)
def double_integrator_dynamics(x: F1, p: F1, f: F1, g: F2) -> None:
    for i in range(f.size):
        f[i] = 0.0
        for j in range(f.size):
            g[i, j] = 1.0 if i == j else 0.0


@njit(cache=True, nogil=True, _nrt=False)
def double_integrator_output(x: F1, p: F1, y: F1, ydot: F1) -> None:
    n = y.size
    for i in range(n):
        y[i], ydot[i] = x[i], x[n + i]


@njit(cache=True, nogil=True, _nrt=False)
def double_integrator_predict(x: F1, p: F1, u: F1, dt: float, taus: F1, Y: F2, V: F1,
                              A: F1) -> bool:  # fmt: skip
    """y + v tau + u tau^2 / 2; |y_dot| <= max(|v|, |v + u dt|) (linear in tau), |y_ddot| = |u|."""
    n = u.size
    for k in range(taus.size):
        tau = taus[k]
        for i in range(n):
            Y[k, i] = x[i] + tau * x[n + i] + 0.5 * tau * tau * u[i]
    for i in range(n):
        V[i] = max(abs(x[n + i]), abs(x[n + i] + dt * u[i]))
        A[i] = abs(u[i])
    return True


@njit(cache=True, nogil=True)
def double_integrator_filter(rows, X, P, rowf, UR, UP, slot, tubes, wf, wi, U, outf,
                             outi):  # type: ignore[no-untyped-def]  # fmt: skip
    filter_rows(double_integrator_dynamics, double_integrator_output, double_integrator_predict,
                rows, X, P, rowf, UR, UP, slot, tubes, wf, wi, U, outf, outi)  # fmt: skip


def double_integrator(n: int) -> Plant:
    """y_ddot = u + w in R^n, x = (y, y_dot)."""
    return Plant("double_integrator", n, n, 2, 2 * n, double_integrator_dynamics,
                 double_integrator_output, double_integrator_predict,
                 entry=double_integrator_filter)  # fmt: skip


# -- the omni robot --------------------------------------------------------------------------
@njit(cache=True, nogil=True, _nrt=False)
def omni_robot_dynamics(x: F1, p: F1, f: F1, g: F2) -> None:
    c, s = math.cos(x[2]), math.sin(x[2])
    f[0] = f[1] = 0.0
    g[0, 0], g[0, 1], g[0, 2] = c, -s, 0.0
    g[1, 0], g[1, 1], g[1, 2] = s, c, 0.0


@njit(cache=True, nogil=True, _nrt=False)
def omni_robot_output(x: F1, p: F1, y: F1, ydot: F1) -> None:
    y[0], y[1] = x[0], x[1]


@njit(cache=True, nogil=True, _nrt=False)
def omni_robot_predict(x: F1, p: F1, u: F1, dt: float, taus: F1, Y: F2, V: F1, A: F1) -> bool:
    """Closed form: int_0^tau e^{i(theta + omega s)} ds = tau sinc(omega tau / 2)
    e^{i(theta + omega tau / 2)} (exact and well conditioned as omega -> 0);
    |x_i_dot| <= |(v1, v2)|, |x_i_ddot| <= |omega| |(v1, v2)|."""
    v1, v2, om = u[0], u[1], u[2]
    c0 = s0 = 0.0
    heading = False  # c0, s0 are taken at the first tau > 0 (the shield's pre-test has none)
    for k in range(taus.size):
        tau = taus[k]
        if tau == 0.0:  # (no motion yet: no trigonometry)
            Y[k, 0], Y[k, 1] = x[0], x[1]
            continue
        if not heading:
            c0, s0, heading = math.cos(x[2]), math.sin(x[2]), True
        half = 0.5 * om * tau
        sh, ch = math.sin(half), math.cos(half)
        mag = tau * (sh / half if half != 0.0 else 1.0)
        # cos, sin of theta + half by the addition formulas: one sine and cosine per sample
        C, S = mag * (c0 * ch - s0 * sh), mag * (s0 * ch + c0 * sh)
        Y[k, 0] = x[0] + (C * v1 - S * v2)
        Y[k, 1] = x[1] + (S * v1 + C * v2)
    speed = math.hypot(v1, v2)
    V[0] = V[1] = speed
    A[0] = A[1] = abs(om) * speed
    return True


@njit(cache=True, nogil=True)
def omni_robot_filter(rows, X, P, rowf, UR, UP, slot, tubes, wf, wi, U, outf,
                      outi):  # type: ignore[no-untyped-def]  # fmt: skip
    filter_rows(omni_robot_dynamics, omni_robot_output, omni_robot_predict,
                rows, X, P, rowf, UR, UP, slot, tubes, wf, wi, U, outf, outi)  # fmt: skip


def omni_robot(v_max: float) -> Plant:
    """The omni robot; every planar velocity |v|_2 <= v_max is realized (|v1|, |v2| <= v_max)."""
    return Plant("omni_robot", 2, 3, 1, 3, omni_robot_dynamics, omni_robot_output,
                 omni_robot_predict, velocity_authority=float(v_max),
                 entry=omni_robot_filter)  # fmt: skip
