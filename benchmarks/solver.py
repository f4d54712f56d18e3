"""Solver benchmark on the 2-player intersection game (reference parameters).

Instances: half from the scenario's initial-state and goal distributions, half mid-episode
states taken from closed-loop receding-horizon play (every player solving the game with the
true goals, warm-started). Every timed solve is cold (zero controls), at tolerance 1e-6.

Reports, per batch size B: forward solves per second and forward+backward solves per second
(backward: gradient of the solution's states with respect to theta and x0), medians of
repeats; the mean Newton iterations; and, on 1024 instances, the converged share and NaN
check. Also the iterations of warm-started receding-horizon solves. The last line of the
output is one JSON object with all figures.

Reliability (``reliability`` in the JSON): for the 4-player intersection and for the
multi-hypothesis game of B-PinE (2 hypotheses, robot plan shared over the horizon), the
first-attempt and final converged shares of cold solves from closed-loop states, and the
share of closed-loop steps in which the 4-player humans fell back to braking.

    python benchmarks/solver.py                 # full run (a few minutes)
    python benchmarks/solver.py --quick         # small batches, a few seconds
    python benchmarks/solver.py --reliability   # the reliability figures only
    python benchmarks/solver.py --autodiff      # automatic (torch.func) game vs hand-written
"""
from __future__ import annotations

import argparse
import json
import platform

import numpy as np
import torch
from bayes_inverse.envs import BatchedSimulation
from bayes_inverse.envs.scenarios import IntersectionScenario, make_scenario
from bayes_inverse.solver import SolverOptions, Status, multi_hypothesis_game, shift_warm_start, solve
from timing import median_time

from bayes_inverse.cli import positive_int

SCENARIO = IntersectionScenario()


def closed_loop_states(game, episodes: int, steps: int, rng: np.random.Generator):
    """States and parameters of ``episodes`` closed-loop episodes at every step ``(E, steps, 8)``."""
    x = torch.as_tensor(SCENARIO.sample_initial_states(rng, episodes))
    theta = torch.as_tensor(SCENARIO.sample_parameters(rng, episodes)[0])
    warm, xs, iters = None, [], []
    for _ in range(steps):
        sol = solve(game, x, theta, warm_start=warm)
        iters.append(sol.iterations.double().mean().item())
        xs.append(x)
        x, warm = sol.states[:, 1], shift_warm_start(game, sol)
    return torch.stack(xs, 1), theta, iters


def instance_pool(game, n: int, rng: np.random.Generator):
    episodes = max(8, n // 16)
    states, theta, warm_iters = closed_loop_states(game, episodes, 60, rng)
    t = torch.as_tensor(rng.integers(5, 60, n // 2))
    e = torch.as_tensor(rng.integers(0, episodes, n // 2))
    mid_x, mid_th = states[e, t], theta[e]
    init_x = torch.as_tensor(SCENARIO.sample_initial_states(rng, n - n // 2))
    init_th = torch.as_tensor(SCENARIO.sample_parameters(rng, n - n // 2)[0])
    x, th = torch.cat((init_x, mid_x)), torch.cat((init_th, mid_th))
    perm = torch.as_tensor(rng.permutation(n))
    return x[perm], th[perm], warm_iters


def _shares(sol) -> dict:
    return {"instances": sol.batch_size, "first_attempt_share": (sol.status == Status.CONVERGED).double().mean().item(),
            "converged_share": sol.converged.double().mean().item(),
            "mean_iterations": sol.iterations.double().mean().item(), "status_counts": sol.status_counts()}


def reliability(rng: np.random.Generator, episodes: int = 32, instances: int = 256) -> dict:
    """Converged shares of the 4-player and multi-hypothesis games, and the 4-player closed loop."""
    out = {}
    sc4 = make_scenario("intersection4")
    sim = BatchedSimulation(sc4, episodes, external=())
    sim.reset(rng)
    for _ in range(sc4.episode_steps):
        sim.step({})
    out["intersection4_closed_loop"] = {"episodes": episodes, "steps": episodes * sc4.episode_steps,
                                        "fallback_steps": int(sim.fallbacks.sum()),
                                        "fallback_share": float(sim.fallbacks.sum()) / (episodes * sc4.episode_steps)}
    e = torch.as_tensor(rng.integers(0, episodes, instances))
    t = torch.as_tensor(rng.integers(0, sc4.episode_steps, instances))
    out["intersection4_cold"] = _shares(solve(sc4.game, sim.states[e, t], sim.theta[e]))
    game = SCENARIO.game
    states, theta, _ = closed_loop_states(game, max(8, instances // 16), 60, rng)
    e = torch.as_tensor(rng.integers(0, states.shape[0], instances))
    t = torch.as_tensor(rng.integers(0, 60, instances))
    other = torch.as_tensor(SCENARIO.sample_parameters(rng, instances)[0])
    w = torch.as_tensor(rng.uniform(0.05, 0.95, instances))
    mh = multi_hypothesis_game(game, SCENARIO.robot, 2, None)
    P = mh.pack_parameters(torch.stack((theta[e], other), 1), torch.stack((w, 1 - w), 1))
    out["multi_hypothesis_cold"] = _shares(solve(mh.game, mh.initial_states(states[e, t]), P))
    for k, v in out.items():
        print(k, {a: b for a, b in v.items() if a != "status_counts"}, flush=True)
    return out


def autodiff_cost(rng: np.random.Generator, sizes=(1, 64)) -> dict:
    """Forward solves/s of the intersection game and of its automatic copy (every model and
    nonlinear term differentiated by ``torch.func``, ``solver.autodiff.automatic_game``), cold,
    same instances, alternating in one run; and the largest state difference of the two."""
    from bayes_inverse.solver.autodiff import automatic_game

    game = SCENARIO.game
    auto = automatic_game(game)
    x, th, _ = instance_pool(game, max(sizes), rng)
    out = {}
    for B in sizes:
        hand = median_time(lambda: solve(game, x[:B], th[:B]), 5)
        aut = median_time(lambda: solve(auto, x[:B], th[:B]), 5)
        diff = (solve(auto, x[:B], th[:B]).states - solve(game, x[:B], th[:B]).states).abs().max().item()
        out[str(B)] = {"hand_written_solves_per_s": B / hand, "automatic_solves_per_s": B / aut,
                       "slowdown": aut / hand, "max_state_difference": diff}
        print(f"B={B:5d}  hand-written {B / hand:7.1f}/s  automatic {B / aut:7.1f}/s  ({aut / hand:.1f}x slower), "
              f"max |state difference| {diff:.1e}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="batch sizes 1, 16 and 64, one repeat")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--reliability", action="store_true", help="only the 4-player and multi-hypothesis converged shares")
    ap.add_argument("--autodiff", action="store_true", help="only the automatic game (torch.func derivatives) vs the hand-written one")
    ap.add_argument("--compile", action="store_true", help="SolverOptions(compile=True): compiled pass kernels (solver/compiled.py)")
    ap.add_argument("--sizes", type=positive_int, nargs="+", default=None, help="batch sizes (default 1 16 256 512 1024; --quick: 1 16 64)")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    if args.reliability:
        print(json.dumps({"reliability": reliability(rng)}))
        return
    if args.autodiff:
        print(json.dumps({"autodiff": autodiff_cost(rng)}))
        return
    game = SCENARIO.game
    sizes = args.sizes if args.sizes is not None else ([1, 16, 64] if args.quick else [1, 16, 256, 512, 1024])
    n_pool = max(sizes)
    x_all, th_all, warm_iters = instance_pool(game, max(n_pool, 64 if args.quick else 1024), rng)
    x_all, th_all = x_all.to(args.device), th_all.to(args.device)
    opts = SolverOptions(tol=1e-6, compile=args.compile)
    out = {"device": args.device, "machine": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
           "torch": torch.__version__, "tol": opts.tol, "compile": args.compile, "per_batch": {}}
    for B in sizes:
        x, th = x_all[:B], th_all[:B]
        repeats = 7 if B <= 16 else 3
        if args.quick:
            repeats = 1
        fwd = median_time(lambda: solve(game, x, th, options=opts), repeats)

        def fwd_bwd():
            tg, xg = th.clone().requires_grad_(), x.clone().requires_grad_()
            sol = solve(game, xg, tg, options=opts)
            (sol.states**2).sum().backward()

        both = median_time(fwd_bwd, repeats)
        sol = solve(game, x, th, options=opts)
        out["per_batch"][str(B)] = {
            "forward_solves_per_s": B / fwd,
            "forward_backward_solves_per_s": B / both,
            "backward_overhead": both / fwd - 1.0,
            "mean_iterations": sol.iterations.double().mean().item(),
        }
        print(f"B={B:5d}  forward {B / fwd:8.1f}/s  fwd+bwd {B / both:8.1f}/s  "
              f"backward +{100 * (both / fwd - 1):.0f}%  iterations {sol.iterations.double().mean():.2f}", flush=True)
    n = x_all.shape[0]
    sol = solve(game, x_all, th_all, options=opts)
    tg = th_all.clone().requires_grad_()
    gsol = solve(game, x_all, tg, options=opts)
    (gsol.states**2).sum().backward()
    out["converged_share"] = sol.converged.double().mean().item()
    out["converged_first_attempt_share"] = (sol.status == 0).double().mean().item()
    out["status_counts"] = sol.status_counts()
    out["instances"] = n
    out["nan_free"] = bool(torch.isfinite(sol.states).all() and torch.isfinite(tg.grad).all())
    out["max_residual_converged"] = sol.residual[sol.converged].max().item()
    out["warm_start_mean_iterations"] = float(np.mean(warm_iters))
    out["best_forward_solves_per_s"] = max(v["forward_solves_per_s"] for v in out["per_batch"].values())
    out["reliability"] = reliability(rng, episodes=8 if args.quick else 32, instances=32 if args.quick else 256)
    print(f"{n} instances: converged {100 * out['converged_share']:.2f}% "
          f"(first attempt {100 * out['converged_first_attempt_share']:.2f}%), NaN-free {out['nan_free']}, "
          f"warm-start iterations {out['warm_start_mean_iterations']:.2f}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
