"""docs/controllers.md is the rendering of docs/controllers.json (never edited by hand); its ratios' errors."""
import json
from pathlib import Path

import numpy as np
import pytest

from eclips_bringup.controller_comparison import CONTROLLERS, RESIDUAL_BLOCKS, ratio_with_error, render

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_controllers_doc_is_the_rendering_of_its_json():
    doc = json.loads((DOCS / "controllers.json").read_text())
    assert (DOCS / "controllers.md").read_text() == render(doc), (
        "docs/controllers.md differs from its JSON: run "
        "`./eclips exec python -m eclips_bringup.controller_comparison --render-only`")
    for case in doc["cases"]:
        for row in case["rows"]:
            assert set(CONTROLLERS) <= set(row), f"a row misses controllers: {sorted(set(CONTROLLERS) - set(row))}"


def test_a_ratio_s_paired_standard_error_is_the_scatter_of_the_ratio_over_realisations():
    rng = np.random.default_rng(4)
    # Two controllers on the same disturbance: their block mean squares share most of their scatter.
    shared = rng.gamma(20.0, 1.0, size=(4000, RESIDUAL_BLOCKS))
    own = rng.gamma(20.0, 0.05, size=(2, 4000, RESIDUAL_BLOCKS))
    numerator, denominator = 1.1 * shared + own[0], shared + own[1]
    results = np.array([ratio_with_error(n, d) for n, d in zip(numerator, denominator)])
    assert np.std(results[:, 0]) == pytest.approx(np.mean(results[:, 1]), rel=0.1)
    ratio, error = ratio_with_error(shared[0], shared[0])
    assert (ratio, error) == (1.0, 0.0)
    with pytest.raises(ValueError, match="block means"):
        ratio_with_error([1.0], [1.0])


def test_the_doc_s_ratios_are_those_of_the_residuals():
    doc = json.loads((DOCS / "controllers.json").read_text())
    for case in doc["cases"]:
        for row in case["rows"]:
            lqg, integrator = row["LQG"], row["integrator"]
            if not (lqg["opened"] or integrator["opened"]):
                ratio, _ = ratio_with_error(lqg["block_variance_m2"], integrator["block_variance_m2"])
                assert ratio == pytest.approx(lqg["residual_rms_m"] / integrator["residual_rms_m"], rel=1e-3)
