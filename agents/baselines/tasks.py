"""Settings made for the sdre-gym tasks, the same for every agent of a comparison.

Per system (:data:`TASKS`):

- **Action bound** ``max_action``: the physical actuator limit of every agent, learned and
  model-based alike (SDRE and LQR clip to it too). It sits above the largest action the SDRE
  controller uses on the true state from the default start, so it does not change SDRE's
  closed loop, and gives the learned agents' ``[-1, 1]`` box a scale that fits the task
  (the env defaults, +-50 N m and +-20, are 5 and 3 times wider).
- **Control period** ``action_repeat`` env steps (:class:`agents.variants.ActionRepeat`): the
  agents, SDRE and LQR included, act every ``action_repeat * dt`` s, and episodes are
  ``1000 / action_repeat`` agent steps long.
- **Discount** from a physical horizon: ``gamma = exp(-dt_agent / tau)`` with ``dt_agent =
  action_repeat * dt`` and the time constant ``tau`` in s, so that a change of control period
  keeps the horizon in seconds.
- **Reward scale** ``reward_scale`` on the training env's rewards (the per-step costs are
  0.001-0.03 at ``dt = 0.01`` s); evaluation envs report the unscaled ``-J``.
- **Training starts** drawn around the env's default initial state with covariance
  ``train_initial_state_cov * I`` (env keyword ``initial_state_cov``); evaluation episodes start
  from the env's default, so training sees more of the state space than it is scored on, and
  no evaluation seed is ever trained on (training seeds are the job's training seed,
  evaluation seeds start at 1000).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["TASKS", "TaskSettings", "discount", "task_settings"]


def discount(dt_agent: float, tau: float) -> float:
    """``gamma = exp(-dt_agent / tau)``: the per-step discount of a horizon of ``tau`` s.

    :param dt_agent: the agent's control period in s, > 0.
    :param tau: the horizon's time constant in s, > 0.
    """
    if not (0 < dt_agent < math.inf) or not (0 < tau < math.inf):
        raise ValueError(f"dt_agent and tau must be finite and > 0, got dt_agent={dt_agent!r}, tau={tau!r}")
    return math.exp(-dt_agent / tau)


@dataclass(frozen=True)
class TaskSettings:
    """The settings of one system (module docstring).

    :ivar env_id: the registered env id.
    :ivar dt: the env's sample time in s.
    :ivar max_action: the symmetric physical action bound (N m for the pendulum).
    :ivar action_repeat: env steps per agent step.
    :ivar tau: the discount's time constant in s.
    :ivar reward_scale: factor on the training rewards.
    :ivar train_initial_state_cov: variance of each state's initial-state randomisation in training.
    """

    env_id: str
    dt: float
    max_action: float
    action_repeat: int
    tau: float
    reward_scale: float
    train_initial_state_cov: float

    @property
    def dt_agent(self) -> float:
        """The agent's control period in s."""
        return self.dt * self.action_repeat

    @property
    def gamma(self) -> float:
        """The per-agent-step discount ``exp(-dt_agent / tau)``."""
        return discount(self.dt_agent, self.tau)

    def eval_kwargs(self) -> dict[str, Any]:
        """Keywords of :func:`agents.variants.make_variant_env` for evaluation (every agent)."""
        return {"max_action": self.max_action, "action_repeat": self.action_repeat}

    def train_kwargs(self) -> dict[str, Any]:
        """Keywords of :func:`agents.variants.make_variant_env` for training (evaluation's plus the
        reward scale and the randomised start)."""
        return {**self.eval_kwargs(), "reward_scale": self.reward_scale,
                "initial_state_cov": self.train_initial_state_cov}

    def as_dict(self) -> dict[str, Any]:
        """JSON-able, with the derived ``dt_agent`` and ``gamma``."""
        return {**asdict(self), "dt_agent": self.dt_agent, "gamma": self.gamma}


#: the settings per system: a 0.05 s control period (5 env steps), a 2.5 s horizon
#: (gamma = exp(-0.02) = 0.980 per agent step), rewards x 10, training starts with covariance 0.25 I
TASKS: dict[str, TaskSettings] = {
    "SDREPendulum-v0": TaskSettings("SDREPendulum-v0", dt=0.01, max_action=15.0, action_repeat=5, tau=2.5,
                                    reward_scale=10.0, train_initial_state_cov=0.25),
    "SDREVanDerPol-v0": TaskSettings("SDREVanDerPol-v0", dt=0.01, max_action=8.0, action_repeat=5, tau=2.5,
                                     reward_scale=10.0, train_initial_state_cov=0.25),
}


def task_settings(env_id: str) -> TaskSettings:
    """The settings of ``env_id``.

    :raises ValueError: for an env id without settings (:data:`TASKS`).
    """
    if env_id not in TASKS:
        raise ValueError(f"no task settings for {env_id!r}; known: {sorted(TASKS)}")
    return TASKS[env_id]
