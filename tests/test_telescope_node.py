"""The telescope node replays a bag frame by frame, in lockstep and in real time."""
import time

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter

from eclips_common.msgconv import from_float64_field, seconds_from_stamp
from eclips_common.qos import LOOP_QOS, RECORD_QOS, TOPIC_DM_STATE, TOPIC_OPD, TOPIC_RECORD_OPD
from eclips_disturbance.bags import write_opd_bag
from eclips_disturbance.pca import pca
from eclips_disturbance.replay import TelescopeSource
from eclips_disturbance.synthetic import generate_sample
from eclips_disturbance.telescope_node import TelescopeNode
from eclips_msgs.msg import DmState, OpdFrame

RATE_HZ = 100.0


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    series = generate_sample("B", duration_s=2.0, rate_hz=400.0, grid_size_px=32, seed=3)
    path = tmp_path_factory.mktemp("bags") / "sample_b_small"
    write_opd_bag(path, series, basis=pca(series, basis_id="sample_b_pca"))
    return path


def telescope(ros_context, small_bag, **overrides):
    params = {"source": "bag", "bag_path": str(small_bag), "rate_hz": RATE_HZ, "replay_mode": "once"}
    params.update(overrides)
    return TelescopeNode(context=ros_context,
                         parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def test_lockstep_replays_every_frame_of_the_bag_as_the_loop_answers(ros_context, spin_until, small_bag):
    probe = Node("fake_loop", context=ros_context)
    answer = probe.create_publisher(DmState, TOPIC_DM_STATE, LOOP_QOS)
    frames, recorded = [], []

    def on_opd(msg):
        frames.append(msg)
        # Before the answer, nothing more may arrive (lookahead 0).
        answer.publish(DmState(state_index=msg.frame_index, answers_frame_index=msg.frame_index))

    probe.create_subscription(OpdFrame, TOPIC_OPD, on_opd, LOOP_QOS)
    probe.create_subscription(OpdFrame, TOPIC_RECORD_OPD, recorded.append, RECORD_QOS)
    # recorded: frame 0 waits for the recorder's subscription too.
    node = telescope(ros_context, small_bag, timing="lockstep", lockstep_lookahead_frames=0, wait_for_loop=False,
                     record_decimation=7, recorded=True)
    expected = TelescopeSource.from_bag(small_bag, RATE_HZ, mode="once",
                                        synthesis_block_frames=node.p["synthesis_block_frames"])
    assert spin_until([node, probe], lambda: node.state == "finished", timeout_s=60)
    spin_until([node, probe], lambda: False, timeout_s=0.3)
    assert [f.frame_index for f in frames] == list(range(expected.num_frames - 1))
    assert [f.frame_index for f in recorded] == list(range(0, expected.num_frames - 1, 7))
    assert all(r == frames[r.frame_index] for r in recorded)
    assert node.inputs_lost == {TOPIC_DM_STATE: 0}
    for f in frames[::37]:
        k = f.frame_index
        assert seconds_from_stamp(f.header.stamp) == pytest.approx((k + 1) / RATE_HZ)
        assert f.exposure_start_s == pytest.approx(k / RATE_HZ)
        opd_m = from_float64_field(f.opd_m, (f.grid_size_px, f.grid_size_px))
        np.testing.assert_array_equal(opd_m, expected.exposure_averaged_opd_m(k + 1, 1 / RATE_HZ))
        assert f.basis_id == "sample_b_pca" and f.exposure_s == pytest.approx(1 / RATE_HZ)


def test_realtime_publishes_at_the_loop_rate(ros_context, spin_until, small_bag):
    node = telescope(ros_context, small_bag, timing="realtime", max_frames=50, wait_for_loop=False)
    probe = Node("listener", context=ros_context)
    arrivals = []
    probe.create_subscription(OpdFrame, TOPIC_OPD, lambda msg: arrivals.append(time.monotonic()), LOOP_QOS)
    assert spin_until([node, probe], lambda: len(arrivals) >= 50, timeout_s=30)
    mean_period_s = np.diff(arrivals).mean()
    assert mean_period_s == pytest.approx(1 / RATE_HZ, rel=0.2)


def test_bag_source_without_a_path_is_refused_by_name(ros_context):
    from eclips_common.params import ParameterError
    with pytest.raises(ParameterError, match="bag_path"):
        TelescopeNode(context=ros_context, parameter_overrides=[Parameter("source", value="bag")])


def synthetic_telescope(ros_context, **overrides):
    params = {"source": "synthetic", "series_duration_s": 1.0, "grid_size_px": 32, "rate_hz": RATE_HZ}
    params.update(overrides)
    return TelescopeNode(context=ros_context,
                         parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def test_synthetic_low_frequency_settings_name_the_basis(ros_context):
    assert synthetic_telescope(ros_context).basis_id == "sample_b_pca"
    node = synthetic_telescope(ros_context, series_knee_hz=0.5, series_low_frequency_line=False)
    assert node.basis_id == "sample_b_knee0.5hz_no_lf_line_pca"


def test_synthetic_knee_at_or_above_the_series_nyquist_is_refused_by_name(ros_context):
    from eclips_common.params import ParameterError
    with pytest.raises(ParameterError, match="series_knee_hz.*Nyquist"):
        synthetic_telescope(ros_context, series_knee_hz=200.0)
