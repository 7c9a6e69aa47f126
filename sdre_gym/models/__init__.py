"""Dynamics as state-dependent-coefficient (SDC) models."""

from sdre_gym.models.base import SDCModel
from sdre_gym.models.discrete import DiscreteModel
from sdre_gym.models.generic import ConvexCombinationModel, ODEModel, numerical_jacobian
from sdre_gym.models.pendulum import PendulumModel
from sdre_gym.models.vanderpol import VanDerPolModel

__all__ = ["SDCModel", "PendulumModel", "VanDerPolModel", "ODEModel", "DiscreteModel", "ConvexCombinationModel",
           "numerical_jacobian"]
