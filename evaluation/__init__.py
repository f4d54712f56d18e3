"""Monte Carlo evaluation: the trial harness, the paper's analysis, figures, scale-out.

``evaluate.py`` at the repository root is the command line; this package holds its parts.
"""
