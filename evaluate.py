"""Monte Carlo evaluation of robot agents: the paper's planning study, tables and figures.

The command line of ``bayes_inverse.evaluation.command`` (installed as ``bayes-inverse-evaluate``
too); ``python evaluate.py --help`` lists its flags.

    python evaluate.py --quick                        # 24 trials per agent, a few minutes
    python evaluate.py --trials 1500                  # the paper's study (six agents)
    python evaluate.py --resume runs/<folder>         # finish an interrupted run
"""
from bayes_inverse.evaluation.command import main

if __name__ == "__main__":
    main()
