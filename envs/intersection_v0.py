"""PettingZoo entry points for the ``intersection`` scenario (version 0).

``parallel_env(**kwargs)``: the parallel environment (see ``parallel_env.py``);
``env(**kwargs)``: the same as an AEC environment.
"""
from pettingzoo.utils.conversions import parallel_to_aec

from .parallel_env import BayesInverseParallelEnv


def parallel_env(**kwargs) -> BayesInverseParallelEnv:
    return BayesInverseParallelEnv(scenario="intersection", **kwargs)


def env(**kwargs):
    return parallel_to_aec(parallel_env(**kwargs))
