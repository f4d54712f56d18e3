import numpy as np
import pytest
from bayes_inverse.envs import make_scenario
from bayes_inverse.envs.observation import ObservationLayout
from bayes_inverse.inference.quality.window_support import features_outside_training_range, outside_training_range


def test_a_coordinate_beyond_the_training_range_is_flagged_and_its_bounds_are_inside():
    rng = np.random.default_rng(0)
    train = rng.uniform(0, 1, (200, 3))
    before = np.stack([train.min(0), train.max(0), [0.5, 1.5, 0.5], [-0.1, 0.5, 2.0]])
    out = outside_training_range(train, before)
    np.testing.assert_array_equal(out, [[False] * 3, [False] * 3, [False, True, False], [True, False, True]])


def test_the_range_check_refuses_mismatched_shapes():
    with pytest.raises(ValueError, match=r"before must be \(B, 3\)"):
        outside_training_range(np.zeros((4, 3)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="N >= 1"):
        outside_training_range(np.zeros((0, 3)), np.zeros((2, 3)))


def test_the_reports_state_labels_name_every_coordinate_of_the_joint_state():
    sc = make_scenario("intersection4")
    labels = list(ObservationLayout.of(sc).state_names)  # the names the report gives out-of-range coordinates
    n = sc.game.structure.xoff[-1]
    assert len(labels) == n == len(set(labels))
    assert "human_n.th" in labels and labels[sc.state_slice(0)][0].startswith("robot.")


def test_a_feature_that_leaves_the_training_range_at_any_step_is_flagged():
    rng = np.random.default_rng(1)
    train = rng.uniform(0, 1, (50, 6, 2))
    inside = rng.uniform(0.2, 0.8, (3, 4, 2))
    inside[1, 2, 0] = 1.3  # feature 0 goes above at one step
    inside[2, 0, 1] = -0.2  # feature 1 goes below at the first step
    np.testing.assert_array_equal(features_outside_training_range(train, inside), [[False, False], [True, False], [False, True]])
    with pytest.raises(ValueError, match=r"windows must be \(B, W, 2\)"):
        features_outside_training_range(train, np.zeros((2, 4, 3)))
