"""bayes-inverse-games: Bayesian inverse dynamic games.

Subpackages: ``bayes_inverse.solver`` (batched differentiable Nash solver), ``.envs``
(driving scenarios, Gymnasium and PettingZoo environments), ``.inference`` (structured VAE and
MLE baselines) and ``.agents`` (robot planners).
"""
__version__ = "0.1.0"
