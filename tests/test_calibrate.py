"""The spring calibration reproduces the stiffness stored in params.py and hits the study's energy."""

import pytest

from baxter_jax import calibrate_spring_stiffness, params


def test_calibration_finds_the_stored_stiffness():
    # rnea (held to MJX at 1e-12) keeps this test fast; params.py was calibrated with MJX
    result = calibrate_spring_stiffness(backend="rnea", dtype="float64")
    assert result["spring_stiffness_N_m"] == pytest.approx(params.SPRING_STIFFNESS_N_M, rel=1e-9)
    assert result["energy_at_k_reevaluated_J"] == pytest.approx(
        params.STUDY_NOMINAL_ENERGY_J, rel=1e-12
    )
    assert result["energy_at_k0_J"] == pytest.approx(
        41.684, abs=1e-3
    )  # docs/model.md: "41.7 J at k = 0"
    assert len(result["roots_N_m"]) == 2 and result["roots_N_m"][1] == pytest.approx(
        7.3e3, rel=0.01
    )
