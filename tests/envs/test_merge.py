"""The merge scenario: its hidden preference decides who goes first."""
import numpy as np
import torch
from bayes_inverse.envs import BatchedSimulation, make_scenario
from bayes_inverse.envs.scenarios.merge import ramp_offset


def test_the_ramp_tapers_into_the_main_lane():
    sc = make_scenario("merge")
    cfg = sc.settings
    assert abs(ramp_offset(-50.0, cfg) + cfg.ramp_offset) < 1e-3 and abs(ramp_offset(50.0, cfg)) < 1e-3
    x = torch.tensor([[-50.0, 12.0, -50.0, 12.0]], dtype=torch.float64)
    P = sc.positions(x)[0]
    assert P[0, 1] == 0 and abs(float(P[1, 1]) + cfg.ramp_offset) < 1e-3  # side by side: the robot in its lane, the human on the ramp
    np.testing.assert_allclose(sc.positions(x.numpy())[0], P.numpy())


def test_the_hidden_preference_decides_the_merge_order():
    torch.set_num_threads(1)
    sc = make_scenario("merge")
    B = 24
    sim = BatchedSimulation(sc, B, external=())
    modes = np.repeat([0, 1], B // 2)
    sim.reset(np.random.default_rng(3), modes=modes)
    for _ in range(sc.episode_steps):  # 8 s: past the merge point
        sim.step({})
    assert int(sim.fallbacks.sum()) == 0
    x = sim.states[:, -1].numpy()
    assert (x[:, 2] > 5).all()  # the human has merged
    ahead = x[:, 2] > x[:, 0]
    assert ahead[modes == 0].mean() <= 0.1 and ahead[modes == 1].mean() >= 0.7
    gap = np.abs(x[:, 2] - x[:, 0])
    assert (gap > 5).all()  # and nobody sits on the other
