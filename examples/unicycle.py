"""Shield a system the package does not ship: a unicycle steered through a look-ahead point.

State x = (px, py, theta), input u = (v, omega) (forward speed, turn rate), parameter
p = (l,) (the look-ahead distance, l > 0). The spec constrains the look-ahead point

    y = (px + l cos theta, py + l sin theta),
    y_dot = R(theta) diag(1, l) (v, omega) + w,

which has relative degree 1 with g = R(theta) diag(1, l) invertible for l > 0 (the unicycle's
own position has no such g: it cannot move sideways). The disturbance w acts on the
position rate (px_dot = v cos theta + w_1, py_dot = v sin theta + w_2), which moves y by
exactly w since the heading is untouched.

Under a held (v, omega) the motion is closed form: theta(tau) = theta + omega tau and
p(tau) = p + v tau sinc(omega tau / 2) (cos, sin)(theta + omega tau / 2). Bounds over the
hold: |y_dot_i| <= |y_dot| = sqrt(v^2 + l^2 omega^2) and |y_ddot_i| <= |omega| sqrt(v^2 +
l^2 omega^2) (y_dot rotates at rate omega with constant length).

``velocity_authority`` stays None: holding u = g^-1 v for a period turns the heading, so
the output does not move on the straight line y + tau v that the viability theorem's
backup premise needs (docs/theory.md §10); the shield then skips that check and flags any
step it cannot verify.

Run: ``python examples/unicycle.py`` (prints whether the spec held in every episode).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from sttcbf_gym import Box, Spec, STTCBFShield
from sttcbf_gym.envs.declared import DeclaredPlantEnv
from sttcbf_gym.plant import Plant

LOOK_AHEAD = 0.3  # l (m)
V_MAX, OMEGA_MAX = 1.5, 4.0  # input box |v| <= V_MAX, |omega| <= OMEGA_MAX


# -- the declaration (the README's example shows these four functions verbatim) ------------
@njit
def dynamics(x, p, f, g):  # y_dot = f + g u
    c, s = math.cos(x[2]), math.sin(x[2])
    f[0] = f[1] = 0.0
    g[0, 0], g[0, 1], g[1, 0], g[1, 1] = c, -p[0] * s, s, p[0] * c


@njit
def output(x, p, y, ydot):
    y[0], y[1] = x[0] + p[0] * math.cos(x[2]), x[1] + p[0] * math.sin(x[2])


@njit
def transition(x, p, u, w, dt):  # exact under held (v, omega) and w on the position rate
    half = 0.5 * u[1] * dt
    mag = dt * (math.sin(half) / half if half != 0.0 else 1.0)
    return np.array([x[0] + u[0] * mag * math.cos(x[2] + half) + w[0] * dt,
                     x[1] + u[0] * mag * math.sin(x[2] + half) + w[1] * dt,
                     x[2] + u[1] * dt])


@njit
def predict(x, p, u, dt, taus, Y, V, A):  # nominal y at x + taus, bounds over the hold
    y, zero = np.empty(2), np.zeros(2)
    for k in range(taus.size):
        output(transition(x, p, u, zero, taus[k]), p, y, y)
        Y[k, 0], Y[k, 1] = y[0], y[1]
    V[:] = math.sqrt(u[0] ** 2 + (p[0] * u[1]) ** 2)  # |y_dot| is constant
    A[:] = abs(u[1]) * V[0]  # y_dot turns at rate omega
    return True


UNICYCLE = Plant("unicycle_look_ahead", n=2, m=2, relative_degree=1, state_size=3,
                 param_size=1, dynamics=dynamics, output=output, predict=predict)  # fmt: skip


def task(t_c: float = 8.0) -> Spec:
    """Start near the origin, reach T at t_c around a wall, stay in X."""
    return Spec.ptras(
        X=Box([-1.0, -1.5], [4.0, 3.5]),
        S=Box([-0.4, -0.4], [0.4, 0.4]),
        T=Box([2.6, 1.6], [3.4, 2.4]),
        t_c=t_c,
        unsafe=[Box([1.2, -1.5], [1.8, 1.2])],
    )


def make_env(spec: Spec | None = None, *, disturbance_bound: float = 0.05,
             disturbance: Any = "random", theta0: float = 0.0) -> DeclaredPlantEnv:  # fmt: skip
    """The unicycle under ``spec`` (default :func:`task`), its look-ahead point at the origin."""
    x0 = [-LOOK_AHEAD * math.cos(theta0), -LOOK_AHEAD * math.sin(theta0), theta0]
    return DeclaredPlantEnv(
        UNICYCLE, spec if spec is not None else task(), transition=transition, x0=x0,
        params=[LOOK_AHEAD], input_lower=[-V_MAX, -OMEGA_MAX], input_upper=[V_MAX, OMEGA_MAX],
        control_period=0.05, disturbance_bound=disturbance_bound, disturbance=disturbance,
        # the tube's faces move at most this fast per axis; the plant realizes every output
        # velocity of norm <= min(V_MAX, l OMEGA_MAX) = 1.2 m/s, so 0.5 leaves room to correct
        tube_options={"max_rate": 0.5},
    )  # fmt: skip


def descend_barrier(env: Any) -> Any:
    """An adversary: the bang-bang action that decreases b fastest (a_j = -sign(db/du_j))."""
    base = env.unwrapped

    def policy(obs: Any) -> np.ndarray:
        y = base.output_of(base.x)[0]
        b_x = base.barrier.derivatives(min(base.t, base.tube.t_c), y, order=1).b_x
        return -np.copysign(1.0, b_x @ base.shield_dynamics()[1]).astype(np.float32)

    return policy


def run_episode(env: Any, policy: Any, seed: int) -> dict[str, Any]:
    """One episode; whether the spec held (``is_success``), its cost and unverified steps."""
    obs, _ = env.reset(seed=seed)
    cost, unverified, done, info = 0.0, 0, False, {}
    while not done:
        obs, _, terminated, truncated, info = env.step(policy(obs))
        cost += info["cost"]
        unverified += int(not info["shield"]["verified"])
        done = terminated or truncated
    return {"spec_held": bool(info["is_success"]), "cost": cost, "unverified": unverified,
            "t": info["t"]}  # fmt: skip


def main(episodes: int = 3, seed: int = 0, disturbance_bound: float = 0.05) -> dict[str, Any]:
    """Shielded episodes of a random and an adversarial policy; prints and returns them."""
    env = STTCBFShield(make_env(disturbance_bound=disturbance_bound))
    rng = np.random.default_rng(seed)
    policies = {
        "random": lambda obs: rng.uniform(-1, 1, 2).astype(np.float32),
        "descend_barrier": descend_barrier(env),
    }
    results = {name: [run_episode(env, pol, seed + k) for k in range(episodes)]
               for name, pol in policies.items()}  # fmt: skip
    for name, runs in results.items():
        held = sum(r["spec_held"] for r in runs)
        print(f"{name}: spec held in {held}/{len(runs)} episodes, "
              f"unverified steps {sum(r['unverified'] for r in runs)}")  # fmt: skip
    return results


if __name__ == "__main__":
    main()
