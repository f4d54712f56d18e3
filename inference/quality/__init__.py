"""The inference-quality report (``report``, the command ``bayes-inverse-report``): posteriors
against exact reference posteriors (``reference_posterior``), their distances and calibration
(``posterior_metrics``), the learned prior against the true one (``prior_summaries``), whether the
observation model explains a window at the truth (``truth_fit``) and whether a window lies where
the training windows do (``window_support``); its Markdown and figures (``report_output``).

It builds on the run-time model (``bayes_inverse.inference``); nothing at run time imports it.
"""
