"""``SolverOptions(compile=True)``: the compiled pass kernels give the eager solver's results."""
import os
import shutil

import numpy as np
import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.solver import SolverOptions, compiled, solve

HAS_COMPILER = any(shutil.which(c) for c in (os.environ.get("CXX", ""), "g++", "clang++") if c)


@pytest.mark.skipif(not HAS_COMPILER, reason="torch.compile's CPU backend needs a C++ compiler")
def test_compiled_kernels_solve_as_the_eager_ones():
    sc = make_scenario("intersection")
    rng = np.random.default_rng(0)
    theta, _ = sc.sample_parameters(rng, 6)
    x0 = torch.as_tensor(sc.sample_initial_states(rng, 6))
    theta = torch.as_tensor(theta)
    fast = SolverOptions(compile=True)
    # one instance, then a batch whose instances finish at different iterations (the active set
    # shrinks, so the kernels see several batch sizes, and the Newton matrix both of its paths)
    for sl in (slice(0, 1), slice(0, 6)):
        a = solve(sc.game, x0[sl], theta[sl])
        b = solve(sc.game, x0[sl], theta[sl], options=fast)
        assert (a.status == b.status).all() and (a.iterations == b.iterations).all()
        torch.testing.assert_close(b.unknowns, a.unknowns, rtol=0, atol=1e-10)
        torch.testing.assert_close(b.multipliers, a.multipliers, rtol=0, atol=1e-10)
    st = sc.game.structure  # compiled once per structure: the same kernel objects on every solve
    assert compiled.pass_kernels(st)[0] is compiled.pass_kernels(st)[0] is st._device_cache[("compiled-kernel", "evaluate")]
    assert ("compiled-kernel", "newton_step") in st._device_cache
    # gradients still come from the (eager) implicit backward
    th = theta[:2].clone().requires_grad_()
    (g,) = torch.autograd.grad(solve(sc.game, x0[:2], th, options=fast).states.sum(), th)
    th2 = theta[:2].clone().requires_grad_()
    (ref,) = torch.autograd.grad(solve(sc.game, x0[:2], th2).states.sum(), th2)
    torch.testing.assert_close(g, ref, rtol=0, atol=1e-8)
