"""Policies on the stable-baselines3 ``predict()`` interface, and one evaluation for all of them."""

from agents.baselines import load_agent, save_agent, train_agent
from agents.evaluation import EpisodeMetrics, evaluate, summarize
from agents.sdre import LQRAgent, SDREAgent
from agents.variants import VARIANTS, make_variant_env

__all__ = [
    "SDREAgent",
    "LQRAgent",
    "EpisodeMetrics",
    "evaluate",
    "summarize",
    "make_variant_env",
    "VARIANTS",
    "train_agent",
    "load_agent",
    "save_agent",
]
