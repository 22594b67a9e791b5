"""Slower end-to-end checks (run by `make test-slow` and in CI)."""

import pytest

from recon.simulate import run_simulation


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["affine", "moving"])
def test_no_failures_and_no_skew_bias_at_1_5_px(scenario):
    summary = run_simulation([1.5], trials=100, seed=0, scenario=scenario)
    (L,) = summary["levels"]
    assert L["failures"] == 0, L["failure_reasons"]
    assert abs(L["intrinsics"]["s"]["mean"] - 0.1) < 2.0
    for k, truth in (("fu", 1000), ("fv", 1000), ("u0", 512), ("v0", 384)):
        assert abs(L["intrinsics"][k]["mean"] - truth) < 2.0
