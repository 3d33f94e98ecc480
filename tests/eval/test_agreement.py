"""The paper's metric against the truth: confusion counts, Kendall's tau against scipy's
definition on hand cases, the bootstrap interval, the standard error of a difference."""

import math

import numpy as np
import pytest

from sacla_jax.eval.agreement import bootstrap_tau, confusion, difference_of_means, kendall_tau, seeds_to_resolve


def test_confusion_by_hand():
    predicted = np.array([1, 1, 1, 0, 0, 0, 0, 1], bool)
    actual = np.array([1, 1, 0, 1, 0, 0, 0, 1], bool)
    c = confusion(predicted, actual)
    assert (c["tp"], c["fp"], c["fn"], c["tn"]) == (3, 1, 1, 3)
    assert c["precision"] == 0.75 and c["recall"] == 0.75 and c["specificity"] == 0.75
    assert c["balanced_accuracy"] == 0.75
    always = confusion(np.ones(8, bool), actual)  # predicting "stable" everywhere is a coin toss
    assert always["balanced_accuracy"] == 0.5 and always["recall"] == 1.0 and always["specificity"] == 0.0
    assert math.isnan(confusion(np.ones(3, bool), np.ones(3, bool))["specificity"])


def test_kendall_tau_by_hand():
    assert kendall_tau([1, 2, 3, 4], [10, 20, 30, 40]) == 1.0
    assert kendall_tau([1, 2, 3, 4], [4, 3, 2, 1]) == -1.0
    # pairs: (1,2) c, (1,3) d, (2,3) d over 3 pairs: (1 - 2) / 3
    assert kendall_tau([1, 2, 3], [1, 3, 2]) == pytest.approx(1 / 3)
    # tau-b with a tie in a: 5 of 6 pairs untied in a, all 6 in b; concordant - discordant = 5
    assert kendall_tau([1, 1, 2, 3], [1, 2, 3, 4]) == pytest.approx(5 / math.sqrt(5 * 6))
    assert math.isnan(kendall_tau([1, 1, 1], [1, 2, 3]))
    with pytest.raises(ValueError, match="same length"):
        kendall_tau([1, 2], [1, 2, 3])


def test_bootstrap_interval_holds_tau_and_is_wide_for_few_noisy_pairs():
    rng = np.random.default_rng(1)
    a = rng.normal(size=20)
    tau, low, high = bootstrap_tau(a, a + 0.05 * rng.normal(size=20))
    assert tau > 0.8 and low <= tau <= high and low > 0.5
    tau, low, high = bootstrap_tau(a, rng.normal(size=20))
    assert low < 0.0 < high and high - low > 0.4


def test_difference_of_means_and_seeds_to_resolve():
    diff, se = difference_of_means([1.0, 3.0], [0.0, 0.0, 0.0])
    assert diff == 2.0 and se == pytest.approx(math.sqrt(2.0 / 2))
    assert seeds_to_resolve(10.0, 15.0) == 18  # 2 (2 * 15 / 10)^2
    assert seeds_to_resolve(0.0, 15.0) is None
