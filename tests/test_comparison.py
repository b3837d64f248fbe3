"""Runs compared against their seed spread: the statistics the benchmark's verdicts are read from."""

from __future__ import annotations

import math

import pytest
from comparison import (  # bench/comparison.py (pytest puts bench/ on the path)
    SeedSummary,
    better_verdict,
    largest_swing,
    near_verdict,
    seed_spread,
    validation_curve,
    worse_components,
)


def test_a_models_seeds_give_mean_sample_std_and_spread() -> None:
    seeds = SeedSummary((0.15, 0.13, 0.16))
    assert seeds.mean == pytest.approx(0.14666666666)
    assert seeds.std == pytest.approx(0.0152752523)  # n - 1, as numpy's std(ddof=1)
    assert seeds.spread == pytest.approx(0.03)
    assert SeedSummary((0.2,)).std == 0.0 and SeedSummary((0.2,)).spread == 0.0
    # a model with one seed says nothing about the spread
    assert seed_spread([seeds, SeedSummary((0.5,)), SeedSummary((0.21, 0.2))]) == pytest.approx(0.03)
    assert seed_spread([SeedSummary((0.5,))]) == 0.0


def test_a_difference_counts_only_beyond_the_seed_spread() -> None:
    assert better_verdict(0.10, [0.15, 0.20], spread=0.03) == "holds beyond the spread"
    assert better_verdict(0.10, [0.12, 0.20], spread=0.03) == "same direction within it"
    assert better_verdict(0.10, [0.09, 0.20], spread=0.03) == "does not hold"  # one of the others is better
    assert better_verdict(0.10, [0.13], spread=0.03) == "same direction within it"  # equal to the spread
    assert near_verdict(0.11, [0.10], spread=0.02) == "yes" and near_verdict(0.13, [0.10], spread=0.02) == "no"


def test_a_claim_that_does_not_hold_says_which_parts_of_the_metric_are_worse() -> None:
    deltaflow = {"EPE/Foreground/Dynamic": 0.35, "EPE/Foreground/Static": 0.031, "EPE/Background/Static": 0.093, "Dynamic IoU": 0.05}
    deflow = {"EPE/Foreground/Dynamic": 0.38, "EPE/Foreground/Static": 0.0175, "EPE/Background/Static": 0.022, "Dynamic IoU": 0.28}
    assert worse_components(deltaflow, deflow) == ["EPE FS 0.031 against 0.018", "EPE BS 0.093 against 0.022",
                                                   "Dynamic IoU 0.050 against 0.280"]  # FD is better: not named
    assert worse_components(deflow, deflow) == []


def test_validation_swing_is_read_from_the_logged_validations_after_the_first_epochs() -> None:
    entries = [
        {"kind": "val", "step": 0, "EPE/Foreground/Dynamic": 9.0},  # a fine-tuning run's step-0 validation: not an epoch
        {"kind": "train", "step": 10, "loss": 1.0},
        {"kind": "val", "step": 50, "EPE/Foreground/Dynamic": 0.9},
        {"kind": "val", "step": 100, "EPE/Foreground/Dynamic": 0.5},  # epoch 1 -> 2: 0.4, before the aim looks
        {"kind": "val", "step": 150, "EPE/Foreground/Dynamic": 0.44},
        {"kind": "val", "step": 200, "EPE/Foreground/Dynamic": 0.47},
    ]
    curve = validation_curve(entries, "EPE/Foreground/Dynamic")
    assert curve == [0.9, 0.5, 0.44, 0.47]
    assert largest_swing(curve, after=2) == pytest.approx(0.06)  # 2 -> 3: 0.06, 3 -> 4: 0.03
    assert largest_swing(curve, after=1) == pytest.approx(0.4)
    assert math.isnan(largest_swing(curve[:2], after=2))  # nothing past epoch 2 to compare
    undefined = validation_curve([*entries, {"kind": "val", "step": 250, "EPE/Foreground/Dynamic": None}], "EPE/Foreground/Dynamic")
    assert math.isnan(undefined[-1]) and math.isnan(largest_swing(undefined, after=2))
