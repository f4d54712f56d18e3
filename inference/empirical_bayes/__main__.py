"""``python -m bayes_inverse.inference.empirical_bayes``: the empirical-Bayes fit's command line
(``empirical_prior_cli``)."""
from .empirical_prior_cli import main

main()
