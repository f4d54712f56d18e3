"""``SolverOptions(compile=True)``: the compiled pass kernels give the eager solver's results."""
import os
import shutil

import numpy as np
import pytest
import torch
from bayes_inverse.envs import make_scenario
from bayes_inverse.solver import SolverOptions, compiled, compiled_solves, solve

HAS_COMPILER = any(shutil.which(c) for c in (os.environ.get("CXX", ""), "g++", "clang++") if c)


def _instances(n):
    sc = make_scenario("intersection")
    rng = np.random.default_rng(0)
    theta, _ = sc.sample_parameters(rng, n)
    return sc, torch.as_tensor(sc.sample_initial_states(rng, n)), torch.as_tensor(theta)


def _same_solve(sc, x0, theta):
    a = solve(sc.game, x0, theta)
    b = solve(sc.game, x0, theta, options=SolverOptions(compile=True))
    assert (a.status == b.status).all() and (a.iterations == b.iterations).all()
    torch.testing.assert_close(b.unknowns, a.unknowns, rtol=0, atol=1e-10)
    torch.testing.assert_close(b.multipliers, a.multipliers, rtol=0, atol=1e-10)


@pytest.mark.skipif(not HAS_COMPILER, reason="torch.compile's CPU backend needs a C++ compiler")
def test_compiled_kernels_solve_an_instance_as_the_eager_ones():
    """One instance (about 40 s of compiling here); the batch and the gradients: the slow test below."""
    sc, x0, theta = _instances(1)
    _same_solve(sc, x0, theta)
    st = sc.game.structure  # compiled once per structure: the same kernel objects on every solve
    assert compiled.pass_kernels(st)[0] is compiled.pass_kernels(st)[0] is st._device_cache[("compiled-kernel", "evaluate")]
    assert ("compiled-kernel", "newton_step") in st._device_cache


@pytest.mark.slow  # about 100 s of compiling for the batch's shapes (make test-all)
@pytest.mark.skipif(not HAS_COMPILER, reason="torch.compile's CPU backend needs a C++ compiler")
def test_compiled_kernels_solve_a_batch_as_the_eager_ones_and_keep_the_gradients():
    # a batch whose instances finish at different iterations (the active set shrinks, so the
    # kernels see several batch sizes, and the Newton matrix both of its paths)
    sc, x0, theta = _instances(6)
    _same_solve(sc, x0, theta)
    # gradients still come from the (eager) implicit backward
    fast = SolverOptions(compile=True)
    th = theta[:2].clone().requires_grad_()
    (g,) = torch.autograd.grad(solve(sc.game, x0[:2], th, options=fast).states.sum(), th)
    th2 = theta[:2].clone().requires_grad_()
    (ref,) = torch.autograd.grad(solve(sc.game, x0[:2], th2).states.sum(), th2)
    torch.testing.assert_close(g, ref, rtol=0, atol=1e-8)


def test_compiled_solves_reaches_every_solve_in_its_block_and_is_restored(monkeypatch):
    """``compiled_solves()`` turns the compiled kernels on for solves whose options say off
    (an environment's, an agent's), nests, and is undone on exit, also after an exception.
    The kernels are replaced by recording eager ones: what is checked is which path a solve
    takes, not torch.compile."""
    taken = []

    def recording(st):
        taken.append(True)
        return compiled.eager_kernels(st)

    monkeypatch.setattr(compiled, "pass_kernels", recording)
    monkeypatch.setattr(compiled, "kernel", lambda st, name, fn: fn)
    sc = make_scenario("highway")
    rng = np.random.default_rng(1)
    theta, _ = sc.sample_parameters(rng, 2)
    x0, theta = torch.as_tensor(sc.sample_initial_states(rng, 2)), torch.as_tensor(theta)
    ref = solve(sc.game, x0, theta)
    assert taken == [] and not compiled.enabled(SolverOptions())
    with compiled_solves():
        assert compiled.enabled(SolverOptions())
        with compiled_solves(False):  # nested: an outer block stays in force
            assert compiled.enabled(SolverOptions())
        got = solve(sc.game, x0, theta, options=SolverOptions(compile=False))
    assert taken == [True]
    torch.testing.assert_close(got.unknowns, ref.unknowns, rtol=0, atol=0)
    with pytest.raises(RuntimeError), compiled_solves():
        raise RuntimeError("inside")
    assert not compiled.enabled(SolverOptions()) and compiled.enabled(SolverOptions(compile=True))
    with compiled_solves(False):
        assert not compiled.enabled(SolverOptions())


def test_a_study_chunk_with_compile_runs_its_solves_in_compiled_solves(monkeypatch):
    """``TrialSpec(compile=True)`` (``evaluate.py --compile``) runs the whole chunk, the
    environment's and the agent's solves, inside ``compiled_solves``."""
    from bayes_inverse.evaluation import harness

    seen = []
    monkeypatch.setattr(harness, "_run_chunk", lambda spec, k, first, n: seen.append(compiled.enabled(SolverOptions())) or ([], {}))
    for flag in (True, False):
        harness.run_chunk(harness.TrialSpec("highway", "GT", 1, compile=flag), 0, 0, 1)
    assert seen == [True, False]
    with pytest.raises(ValueError, match="compile must be a bool"):
        harness.TrialSpec("highway", "GT", 1, compile="yes")
