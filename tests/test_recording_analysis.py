"""Offline analysis on synthetic run bags: known sinusoids give known rms, PSD peaks and contrast."""
import json

import numpy as np
import pytest

from eclips_analysis import analyze
from eclips_analysis.contrast_model import STAND_IN_FLOOR_INTENSITY, STAND_IN_INTENSITY_PER_M2
from eclips_analysis.recording import RunRecorder, TopicSpec, qos_from_profile
from eclips_common.qos import LOOP_QOS
from eclips_disturbance.bags import write_opd_bag

MODAL = "eclips_msgs/msg/ModalVector"
# The ModalVector topics of the loop before DmCommand carried the series (bags recorded then).
TOPIC_TRUE_RESIDUAL, TOPIC_TRUE_DISTURBANCE, TOPIC_RECONSTRUCTED = (
    "/wfs/true_residual", "/wfs/true_disturbance", "/rtc/residual")
RATE_HZ = 1024.0
NUM_FRAMES = 4096                                  # 4 s: whole periods of every sinusoid
NPERSEG = 1024                                     # 1 Hz bins
RES_AMPLITUDE_M = np.array([2e-12, 1e-12, 0.0])
RES_FREQUENCY_HZ = np.array([50.0, 120.0, 0.0])
RES_STATIC_M = np.array([0.0, 0.0, 0.5e-12])
DIST_AMPLITUDE_M = np.array([20e-12, 10e-12, 5e-12])
DIST_FREQUENCY_HZ = np.array([3.0, 7.0, 11.0])
ESTIMATE_OFFSET_M = 0.1e-12


def true_series():
    t = np.arange(NUM_FRAMES)[:, None] / RATE_HZ
    residual = RES_AMPLITUDE_M * np.sin(2 * np.pi * RES_FREQUENCY_HZ * t) + RES_STATIC_M
    disturbance = DIST_AMPLITUDE_M * np.sin(2 * np.pi * DIST_FREQUENCY_HZ * t)
    return residual, disturbance


def write_run(path, *, finish=True, quantities=None):
    """A run bag as the recorder writes it; ``finish=False`` leaves it as a killed writer does."""
    specs = [TopicSpec(t, MODAL, qos_from_profile(LOOP_QOS))
             for t in (TOPIC_TRUE_RESIDUAL, TOPIC_TRUE_DISTURBANCE, TOPIC_RECONSTRUCTED)]
    recorder = RunRecorder(path, specs, custom_data={"eclips.config_yaml": "rtc:\n  ros__parameters:\n    gain: 0.5\n"})
    recorder.open()
    ts = recorder.typestore
    cls, header, stamp = ts.types[MODAL], ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    quantities = quantities or {TOPIC_TRUE_RESIDUAL: cls.TRUE_RESIDUAL, TOPIC_TRUE_DISTURBANCE: cls.DISTURBANCE,
                                TOPIC_RECONSTRUCTED: cls.RECONSTRUCTED_RESIDUAL}
    residual, disturbance = true_series()
    values = {TOPIC_TRUE_RESIDUAL: residual, TOPIC_TRUE_DISTURBANCE: disturbance,
              TOPIC_RECONSTRUCTED: residual + ESTIMATE_OFFSET_M}
    for k in range(NUM_FRAMES):
        t_ns = round(k * 1e9 / RATE_HZ)
        for topic, series in values.items():
            msg = cls(header=header(stamp=stamp(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=""),
                      frame_index=k, basis_id="test_basis", quantity=quantities[topic],
                      coefficients_m=series[k])
            recorder.offer(topic, t_ns, ts.serialize_cdr(msg, MODAL))
    if finish:
        recorder.close()
    else:
        recorder.flush()
        recorder._writer.storage.bio.close()       # killed: no summary, no metadata.yaml
    return path


@pytest.fixture(scope="module")
def analysed(tmp_path_factory):
    root = tmp_path_factory.mktemp("analysis")
    bags = [write_run(root / "closed_loop"), write_run(root / "killed_run", finish=False)]
    out = root / "out"
    assert analyze.main([str(b) for b in bags] + ["-o", str(out), "--nperseg", str(NPERSEG)]) == 0
    return out, json.loads((out / "summary.json").read_text())


def test_every_output_is_written_and_linked(analysed):
    out, summary = analysed
    report = (out / "report.md").read_text()
    assert (out / "comparison_psd.png").stat().st_size > 1000
    for run in summary["runs"]:
        for name in ("psd.png", "residual.png", "contrast.png", "series.npz"):
            path = out / run["output_folder"] / name
            assert path.stat().st_size > 1000, path
            if name.endswith(".png"):
                assert f"({run['output_folder']}/{name})" in report
    assert "STAND-IN" in report and "not available" in report
    assert [r["recovered"] is not None for r in summary["runs"]] == [False, True]


def test_rms_psd_peaks_and_estimation_error_match_the_sinusoids(analysed):
    _, summary = analysed
    for run in summary["runs"]:
        assert run["rate_hz"] == pytest.approx(RATE_HZ)
        assert run["series"]["residual"]["frames"] == NUM_FRAMES
        assert run["series"]["residual"]["missing_frames"] == 0
        expected_rms = np.sqrt(RES_AMPLITUDE_M ** 2 / 2 + RES_STATIC_M ** 2)
        np.testing.assert_allclose(run["per_mode"]["residual_rms_m"], expected_rms, rtol=1e-9)
        assert run["total"]["residual_rms_m"] == pytest.approx(np.sqrt((expected_rms ** 2).sum()), rel=1e-9)
        np.testing.assert_allclose(run["per_mode"]["disturbance_rms_m"], DIST_AMPLITUDE_M / np.sqrt(2), rtol=1e-9)
        assert run["per_mode"]["residual_psd_peak_hz"][:2] == pytest.approx(RES_FREQUENCY_HZ[:2])
        np.testing.assert_allclose(run["per_mode"]["estimation_error_rms_m"], ESTIMATE_OFFSET_M, rtol=1e-6)
        assert run["welch"]["df_hz"] == pytest.approx(1.0)


def test_psd_integrates_to_the_mean_square(analysed):
    out, summary = analysed
    series = np.load(out / summary["runs"][0]["output_folder"] / "series.npz")
    df_hz = series["f_hz"][1] - series["f_hz"][0]
    power = series["psd_residual_m2_per_hz"].sum(axis=1) * df_hz
    np.testing.assert_allclose(power[:2], RES_AMPLITUDE_M[:2] ** 2 / 2, rtol=0.02)
    dist_power = series["psd_disturbance_m2_per_hz"].sum(axis=1) * df_hz
    np.testing.assert_allclose(dist_power, DIST_AMPLITUDE_M ** 2 / 2, rtol=0.02)


def test_long_exposure_contrast_follows_the_stand_in_model(analysed):
    out, summary = analysed
    run = summary["runs"][0]
    expected_rms = np.sqrt(RES_AMPLITUDE_M ** 2 / 2 + RES_STATIC_M ** 2)
    expected = STAND_IN_FLOOR_INTENSITY + STAND_IN_INTENSITY_PER_M2 * (expected_rms ** 2).sum()
    assert run["total"]["long_exposure_intensity"] == pytest.approx(expected, rel=1e-9)
    assert run["total"]["floor_intensity"] == pytest.approx(STAND_IN_FLOOR_INTENSITY)
    assert run["total"]["disturbance_long_exposure_intensity"] > run["total"]["long_exposure_intensity"]
    series = np.load(out / run["output_folder"] / "series.npz")
    # Eq. 10 is linear in the second moments: the frames average to the long exposure.
    assert series["contrast_per_frame"].mean() == pytest.approx(expected, rel=1e-9)
    assert run["prediction"] is None and run["has_config"]


def test_a_prediction_is_reported_beside_the_measurement(tmp_path, monkeypatch):
    predicted_m2 = np.array([1e-24, 1e-24, 1e-24])
    monkeypatch.setattr(analyze, "predict", lambda config: predicted_m2 if config["rtc"] else None)
    bag = write_run(tmp_path / "run")
    assert analyze.main([str(bag), "-o", str(tmp_path / "out")]) == 0
    run = json.loads((tmp_path / "out" / "summary.json").read_text())["runs"][0]
    assert run["prediction"]["total_rms_m"] == pytest.approx(np.sqrt(3e-24))
    assert "predicted long-exposure intensity" in (tmp_path / "out" / "report.md").read_text()


def test_bags_without_what_the_analysis_needs_are_refused_by_name(tmp_path, capsys):
    opd_only = write_opd_bag(tmp_path / "opd_only", np.zeros((4, 8, 8)), rate_hz=10.0,
                             pixel_scale_m=1.0, pupil_id="p")
    assert analyze.main([str(opd_only), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "no eclips_msgs/msg/ModalVector topic" in err and "/telescope/opd [eclips_msgs/msg/OpdFrame]" in err
    no_truth = write_run(tmp_path / "no_truth", quantities={
        TOPIC_TRUE_RESIDUAL: "command", TOPIC_TRUE_DISTURBANCE: "command", TOPIC_RECONSTRUCTED: "command"})
    assert analyze.main([str(no_truth), "-o", str(tmp_path / "out")]) == 2
    assert "TRUE_RESIDUAL" in capsys.readouterr().err
    (tmp_path / "not_a_bag").mkdir()
    assert analyze.main([str(tmp_path / "not_a_bag"), "-o", str(tmp_path / "out")]) == 2
    assert "no metadata.yaml and no .mcap file" in capsys.readouterr().err
