"""Policies on the stable-baselines3 ``predict()`` interface, and one evaluation for all of them."""

from agents.evaluation import EpisodeMetrics, evaluate, summarize
from agents.sdre import LQRAgent, SDREAgent

__all__ = ["SDREAgent", "LQRAgent", "EpisodeMetrics", "evaluate", "summarize"]
