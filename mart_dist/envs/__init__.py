from .base import Environment, Observation, StepInfo, make_env

__all__ = ["Environment", "Observation", "StepInfo", "make_env"]
