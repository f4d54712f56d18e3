"""A batch is many independent problems: every instance solves as if it were alone.

For the plain and the multi-hypothesis games of every scenario, cold, warm-started and with
stale warm starts (another instance's plan, which forces stalls and in-loop retries), each
instance's status, iteration count and trajectory are the same alone and in any batch.
"""
import numpy as np
import pytest
import torch
from bayes_inverse.envs.scenarios import SCENARIOS, make_scenario
from bayes_inverse.solver import SolverOptions, Status, WarmStart, multi_hypothesis_game, shift_warm_start, solve


def _rows(w: WarmStart | None, i) -> WarmStart | None:
    if w is None:
        return None
    return WarmStart(w.U[i], w.slacks[i], w.multipliers[i], None if w.valid is None else w.valid[i])


def _problems(name: str, batch: int, hypotheses: bool, seed: int = 0):
    """``(game, x0, theta, warm)``: mid-episode states with a mix of cold rows, good warm starts
    and wrong ones."""
    sc = make_scenario(name)
    rng = np.random.default_rng(seed)
    x0, theta, _ = sc.sample_episodes(rng, batch)
    x, th = torch.as_tensor(x0), torch.as_tensor(theta)
    game = sc.game
    if hypotheses:
        mh = multi_hypothesis_game(sc.game, sc.robot, 2, None)
        other, _ = sc.sample_parameters(rng, batch)
        thetas = torch.stack((th, torch.as_tensor(other)), 1)
        weights = torch.as_tensor(rng.uniform(0.1, 0.9, batch))
        game, x, th = mh.game, mh.initial_states(x), mh.pack_parameters(thetas, torch.stack((weights, 1 - weights), 1))
    warm = None
    for _ in range(6):  # a few receding-horizon steps into the episode
        sol = solve(game, x, th, warm_start=warm)
        x, warm = sol.states[:, 1], shift_warm_start(game, sol)
    # 0: cold, 1: its own shifted plan, 2: a wrong one (noisy controls, slacks 0.1, multipliers
    # at the floor): the first attempt stalls and retries while the others still iterate
    kind = torch.as_tensor(rng.integers(0, 3, batch))
    noise = torch.as_tensor(rng.normal(0.0, 0.3, warm.U.shape))
    bad = (kind == 2)[:, None]
    w = WarmStart(torch.where(bad, warm.U + noise, warm.U),
                  torch.where(bad[..., None], torch.full_like(warm.slacks, 0.1), warm.slacks),
                  torch.where(bad[..., None], torch.full_like(warm.multipliers, 1e-8), warm.multipliers),
                  (kind > 0) & warm.valid)
    return game, x, th, w


def _assert_same(batched, alone, i, j):
    assert int(batched.status[i]) == int(alone.status[j]), (i, batched.status.tolist(), alone.status.tolist())
    assert int(batched.iterations[i]) == int(alone.iterations[j])
    torch.testing.assert_close(batched.states[i], alone.states[j], atol=1e-8, rtol=0)


@pytest.mark.parametrize("hypotheses", [False, True], ids=["plain", "multi-hypothesis"])
@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_each_instance_solves_as_if_alone(name, hypotheses):
    B = 6 if name == "intersection4" else 10
    game, x, th, w = _problems(name, B, hypotheses)
    for warm in (None, w):
        full = solve(game, x, th, warm_start=warm)
        for i in range(B):
            _assert_same(full, solve(game, x[[i]], th[[i]], warm_start=_rows(warm, [i])), i, 0)


def test_random_batch_compositions_do_not_change_results():
    """Subsets and orders of a batch that mixes easy, hard and stale-warm-started instances."""
    game, x, th, w = _problems("intersection", 16, False, seed=5)
    opts = SolverOptions(max_iter=8)  # a short first attempt: many instances retry mid-batch
    ref = solve(game, x, th, warm_start=w, options=opts)
    assert (ref.status == Status.CONVERGED_AFTER_RETRY).sum() >= 2  # the property is exercised
    rng = np.random.default_rng(0)
    for _ in range(6):
        pick = torch.as_tensor(rng.choice(16, size=int(rng.integers(2, 16)), replace=False))
        sub = solve(game, x[pick], th[pick], warm_start=_rows(w, pick), options=opts)
        for j, i in enumerate(pick.tolist()):
            _assert_same(ref, sub, i, j)


def test_a_retry_does_not_scramble_the_others():
    """The bug this file was written for: a restart reordered the active set while every
    instance was still iterating, and the rows of different instances were swapped."""
    game, x, th, w = _problems("intersection", 8, False, seed=0)
    noise = torch.as_tensor(np.random.default_rng(0).normal(0.0, 0.3, w.U.shape))
    odd = torch.arange(8) % 2 == 1  # even rows cold, odd rows from a wrong warm start
    w = WarmStart(w.U + noise, torch.full_like(w.slacks, 0.1), torch.full_like(w.multipliers, 1e-8), odd)
    full = solve(game, x, th, warm_start=w)
    assert (full.status[odd] == Status.CONVERGED_AFTER_RETRY).any()
    for i in range(8):
        _assert_same(full, solve(game, x[[i]], th[[i]], warm_start=_rows(w, [i])), i, 0)
