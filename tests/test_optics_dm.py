"""64x64 Gaussian DM: surfaces, stroke clipping, modal fitting (issue 5)."""
import numpy as np
import pytest

from eclips_disturbance.synthetic import generate_sample
from eclips_dm.dm import REFLECTION_FACTOR, DeformableMirror, ModalDm


@pytest.fixture(scope="module")
def dm():
    return DeformableMirror()


@pytest.fixture(scope="module")
def modal(dm):
    return ModalDm(dm, generate_sample("B", duration_s=0.05).modes_m[:20])


def test_single_actuator_influence(dm):
    act = np.zeros(dm.num_actuators)
    act[32 * 64 + 32] = 1e-9
    surf = dm.surface_m(act)
    # Actuators sit on pixel corners (0.5 px from the 4 nearest pixel centres);
    # w is set by a crosstalk of 0.15 at one pitch (2 px).
    w2_px = 4 / (-2 * np.log(0.15))
    assert surf.max() == pytest.approx(1e-9 * np.exp(-0.5 / (2 * w2_px)), rel=1e-6)
    assert np.sum(surf > 0.99 * surf.max()) == 4
    np.testing.assert_allclose(dm.opd_m(act), REFLECTION_FACTOR * surf)


def test_stroke_clipping_is_counted():
    dm = DeformableMirror(stroke_m=1e-7)
    act = np.zeros(dm.num_actuators)
    act[:3] = [2e-7, -5e-7, 5e-8]
    surf = dm.surface_m(act)
    assert dm.clip_count == 2
    assert np.abs(surf).max() <= 1e-7 * 1.5


def test_modal_fit_reproduces_each_mode_with_reported_error(modal, dm):
    mask = dm.pupil.mask
    err = modal.fitting_error_fraction
    assert err.shape == (20,)
    # Measured: 7 % for the smooth mode, 23-36 % for the segment-phasing modes
    # (piston/tip/tilt steps across 6 mm gaps that 0.234 m actuators cannot follow).
    assert np.all(err < 0.40)
    assert np.all(modal.fitting_error_m(10e-12) < 4e-12)
    c = np.zeros(20)
    c[1] = 10e-12
    opd = modal.opd_m(c)
    np.testing.assert_allclose(opd, 2 * dm.surface_m(modal.actuators_m(c)), atol=1e-18)
    # The fitted OPD correlates with the mode it fits.
    mode = generate_sample("B", duration_s=0.05).modes_m[1]
    corr = np.sum(opd[mask] * mode[mask]) / np.sqrt(np.sum(opd[mask] ** 2) * np.sum(mode[mask] ** 2))
    assert corr > 0.9


def test_bad_shapes_raise(dm, modal):
    with pytest.raises(ValueError, match="actuator_m"):
        dm.opd_m(np.zeros(10))
    with pytest.raises(ValueError, match="coefficients_m"):
        modal.opd_m(np.zeros(3))
    with pytest.raises(ValueError, match="modes_m"):
        ModalDm(dm, np.zeros((2, 64, 64)))
