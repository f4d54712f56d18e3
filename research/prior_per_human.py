"""Each human's learned prior against the true one, for scenarios of several humans (the 4-player
intersection): per human and per own mode (left / straight), the weight and the mean of that
human's hidden parameters under each model's prior, against the scenario's true prior
(``inference.prior_summaries.per_human_summary``; the report shows the same for one model).

    python research/prior_per_human.py --models inference/checkpoints/intersection4.pt \
        runs/eb4/prior.pt [--samples 20000] [--out results/.../prior_per_human.json]

Prints (and with ``--out`` writes) ``{"per_human": {model: [per human: {mode: {weight,
true_weight, mean, true_mean, max_abs_mean_error}}]}, "largest": {model: {weight_error,
mean_error}}}``.
"""
from __future__ import annotations

import argparse

from bayes_inverse.inference.belief import Belief
from bayes_inverse.inference.checkpoints import load_model
from bayes_inverse.inference.quality.prior_summaries import largest_errors, per_human_summary
from result_output import emit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", required=True)
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    result = {}
    for path in args.models:
        model = load_model(path)
        result[path] = per_human_summary(Belief(model), model.scenario, args.samples, args.seed)
    emit({"per_human": result, "largest": {p: largest_errors(r) for p, r in result.items()},
          "samples": args.samples, "seed": args.seed}, args.out)


if __name__ == "__main__":
    main()
