"""bayes-inverse-games: Bayesian inverse dynamic games.

Subpackages: ``bayes_inverse.solver`` (batched differentiable Nash solver), ``.envs``
(driving scenarios, Gymnasium and PettingZoo environments), ``.inference`` (structured VAE and
MLE baselines) and ``.agents`` (robot planners). Importing the package registers the
Gymnasium environments ``BayesInverse/Intersection-v0``, ``BayesInverse/Highway-v0``,
``BayesInverse/Intersection4-v0`` and ``BayesInverse/Merge-v0`` (one per scenario).
"""
__version__ = "0.1.0"

from .envs.registration import register_environments as _register

_register()
