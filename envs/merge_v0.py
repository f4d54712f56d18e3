"""PettingZoo entry points of the ``merge`` scenario, version 0: ``parallel_env(**kwargs)``, ``env(**kwargs)`` (AEC)."""
from .parallel_env import version_module

parallel_env, env = version_module("merge")
