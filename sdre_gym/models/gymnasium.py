"""Models of Gymnasium's own control tasks, so their envs can be filtered and controlled.

Each function returns a :class:`~sdre_gym.models.DiscreteModel` that reproduces the env's
map step for step, its clipping included, for the actions of its ``float32`` action space
(the envs compute part of their step in ``float32``, and so do these maps).

``Pendulum-v1`` with only a noisy angle observed is
``EstimatedObservation(NoisyObservation(gym.make("Pendulum-v1"), observe=angle_of_pendulum_v1, noise_cov=0.05**2),
"ukf", model=pendulum_v1(meas_std=0.05), prior_mean=..., prior_cov=...)``, or ``sdre_gym.make_estimated`` in one
call (docs/wrapping.md).
"""

from __future__ import annotations

import math

import numpy as np

from sdre_gym.models.discrete import DiscreteModel
from sdre_gym.validation import check_positive

__all__ = ["pendulum_v1", "mountain_car_continuous", "angle_of_pendulum_v1"]

_F32 = np.float32


def angle_of_pendulum_v1(observation: np.ndarray) -> np.ndarray:
    """The angle ``(1,)`` in ``(-pi, pi]`` from ``Pendulum-v1``'s observation ``[cos, sin, speed]``."""
    obs = np.asarray(observation, dtype=np.float64)
    return np.array([math.atan2(obs[1], obs[0])])


def pendulum_v1(
    *, g: float = 10.0, m: float = 1.0, l: float = 1.0, dt: float = 0.05,  # noqa: E741 - Gymnasium's symbol
    max_speed: float = 8.0, max_torque: float = 2.0, process_std: float = 1e-3, meas_std: float = 0.05,
    measure: str = "angle",
) -> DiscreteModel:
    """``Pendulum-v1`` (``gymnasium.envs.classic_control.PendulumEnv``) as a discrete model.

    ============  ===========================================================================
    state         ``x = (theta, theta_dot)``: the angle from upright in rad (as the env keeps
                  it, unwrapped; an angle state for the filters) and its speed in rad/s
    action        ``u = (torque,)`` in N m, clipped to ``[-max_torque, max_torque]``
    map           ``w' = clip(w + (3 g / (2 l) sin(theta) + 3 / (m l^2) u) dt, +-max_speed)``,
                  ``theta' = theta + w' dt`` (semi-implicit Euler, as the env)
    measurement   ``measure="angle"``: ``y = theta`` wrapped to (-pi, pi] (an angle output;
                  use :func:`angle_of_pendulum_v1` with :class:`~sdre_gym.wrappers.NoisyObservation`);
                  ``"full"``: the env's observation ``(cos theta, sin theta, theta_dot)``
    target        the upright ``(0, 0)``, a fixed point of the map
    weights       ``Q = diag(1, 0.1)``, ``R = 0.001``: the env's cost
    ============  ===========================================================================

    The env itself is noise-free; ``process_std`` (per step, both states) and ``meas_std`` are
    what the filters assume (the measurement noise you add with ``NoisyObservation``).

    :param g: gravity in m/s^2, > 0 (the env's default).
    :param m: mass in kg, > 0 (the env's default).
    :param l: length in m, > 0 (the env's default).
    :param dt: the env's step in s, > 0.
    :param max_speed: the env's speed clip in rad/s, > 0.
    :param max_torque: the env's torque bound in N m, > 0.
    :param process_std: per-step process-noise standard deviation assumed by the filters, > 0.
    :param meas_std: measurement-noise standard deviation of the angle (rad), > 0.
    :param measure: ``"angle"`` or ``"full"``.
    :raises ValueError: naming a bad parameter.
    """
    g, m, l, dt = (check_positive(v, k) for v, k in ((g, "g"), (m, "m"), (l, "l"), (dt, "dt")))
    max_speed, max_torque = check_positive(max_speed, "max_speed"), check_positive(max_torque, "max_torque")
    process_std, meas_std = check_positive(process_std, "process_std"), check_positive(meas_std, "meas_std")
    if measure not in ("angle", "full"):
        raise ValueError(f"measure must be 'angle' or 'full', got {measure!r}")
    a, b = 3 * g / (2 * l), 3.0 / (m * l**2)

    def F(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        th, thdot = x[0], x[1]
        torque = np.clip(_F32(u[0]), -max_torque, max_torque)  # the env clips its float32 action
        newthdot = np.clip(thdot + (a * np.sin(th) + b * torque) * dt, -max_speed, max_speed)
        return np.array([th + newthdot * dt, newthdot], dtype=np.float64)

    def jac_x(x: np.ndarray, u: np.ndarray) -> np.ndarray:  # away from the speed clip
        c = a * math.cos(x[0]) * dt
        return np.array([[1.0 + c * dt, dt], [c, 1.0]])

    def jac_u(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([[b * dt * dt], [b * dt]])

    angle = measure == "angle"
    if angle:
        def h(x: np.ndarray) -> np.ndarray:
            return np.array([math.remainder(x[0], 2.0 * math.pi)])

        def jac_h(x: np.ndarray) -> np.ndarray:
            return np.array([[1.0, 0.0]])
    else:
        def h(x: np.ndarray) -> np.ndarray:
            return np.array([math.cos(x[0]), math.sin(x[0]), x[1]])

        def jac_h(x: np.ndarray) -> np.ndarray:
            return np.array([[-math.sin(x[0]), 0.0], [math.cos(x[0]), 0.0], [0.0, 1.0]])
    return DiscreteModel(
        F, h, n_state=2, n_action=1, n_obs=1 if angle else 3, x_target=(0.0, 0.0), dt=dt,
        process_cov=np.full(2, process_std**2), meas_cov=np.full(1 if angle else 3, meas_std**2), jac_x=jac_x,
        jac_u=jac_u, jac_h=jac_h, Q=(1.0, 0.1), R=0.001, action_low=-max_torque, action_high=max_torque,
        state_low=(-np.inf, -max_speed), state_high=(np.inf, max_speed), state_names=("theta", "theta_dot"),
        angle_states=(0,), angle_outputs=(0,) if angle else (),
    )


def mountain_car_continuous(*, process_std: float = 1e-4, meas_std: float = 0.01) -> DiscreteModel:
    """``MountainCarContinuous-v0`` as a discrete model (position measured).

    ============  ===========================================================================
    state         ``x = (position, velocity)``, ``position`` in ``[-1.2, 0.6]``, ``|velocity| <= 0.07``
    action        ``u = (force,)`` clipped to ``[-1, 1]``
    map           ``v' = clip(v + 0.0015 force - 0.0025 cos(3 p), +-0.07)``,
                  ``p' = clip(p + v', -1.2, 0.6)``, ``v' = 0`` at the left wall when moving left;
                  rounded to float32 as the env stores its state
    measurement   ``y = position``
    target        the valley floor ``(-pi/6, 0)`` (in float32), the fixed point without force
    ============  ===========================================================================

    :param process_std: per-step process-noise standard deviation the filters assume, > 0.
    :param meas_std: measurement-noise standard deviation of the position, > 0.
    """
    process_std, meas_std = check_positive(process_std, "process_std"), check_positive(meas_std, "meas_std")
    power, max_speed, min_pos, max_pos = 0.0015, 0.07, -1.2, 0.6

    def F(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        # the env stores its state in float32 after a step (and computes in float32), but its reset
        # state is float64: a value that float32 holds exactly is taken as float32
        position, velocity = (_F32(v) if _F32(v) == v else np.float64(v) for v in (x[0], x[1]))
        force = min(max(_F32(u[0]), -1.0), 1.0)
        velocity += force * power - 0.0025 * math.cos(3 * position)
        velocity = min(max(velocity, -max_speed), max_speed)
        position = min(max(position + velocity, min_pos), max_pos)
        if position == min_pos and velocity < 0:
            velocity = 0
        return np.array([position, velocity], dtype=np.float32).astype(np.float64)

    def jac_x(x: np.ndarray, u: np.ndarray) -> np.ndarray:  # inside the walls and the speed limit
        s = 0.0075 * math.sin(3 * x[0])
        return np.array([[1.0 + s, 1.0], [s, 1.0]])

    def jac_u(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([[power], [power]])

    target = (float(_F32(-math.pi / 6)), 0.0)  # the fixed point as the float32 state holds it
    return DiscreteModel(
        F, lambda x: x[:1].copy(), n_state=2, n_action=1, n_obs=1, x_target=target, dt=1.0,
        process_cov=np.full(2, process_std**2), meas_cov=meas_std**2, jac_x=jac_x, jac_u=jac_u,
        jac_h=lambda x: np.array([[1.0, 0.0]]), action_low=-1.0, action_high=1.0,
        state_low=(min_pos, -max_speed), state_high=(max_pos, max_speed), state_names=("position", "velocity"),
    )
