"""The empirical-Bayes prior fit: a mixture prior fitted to the training windows' (or episodes')
marginal likelihood by Monte Carlo EM through batched solves (``empirical_prior``), with its
proposals, starts, kept candidates, Gauss-Newton stages and mixture factors. The command line:
``python -m bayes_inverse.inference.empirical_bayes --help``.

It builds on the run-time model (``bayes_inverse.inference``); nothing at run time imports it.
"""
