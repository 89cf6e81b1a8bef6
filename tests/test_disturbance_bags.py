"""Bags of OPD frames: rosbag2 layout, bit-identical read-back through rosbags
and through the mcap library, no partial bag on error."""
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from eclips_disturbance import bags, pca, synthetic

MSG_DIR = Path(__file__).resolve().parents[1] / "src" / "eclips_msgs" / "msg"


@pytest.fixture(scope="module")
def series():
    return synthetic.generate_sample("B", duration_s=0.05, grid_size_px=32)


@pytest.fixture(scope="module")
def bag(series, tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "sample_b"
    return bags.write_opd_bag(path, series, basis=pca.pca(series), msg_dir=MSG_DIR)


def test_layout_is_rosbag2_v9_mcap(bag):
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9
    assert meta["storage_identifier"] == "mcap"
    topic = meta["topics_with_message_count"][0]
    assert topic["topic_metadata"]["name"] == "/telescope/opd"
    assert topic["topic_metadata"]["type"] == "eclips_msgs/msg/OpdFrame"
    assert topic["topic_metadata"]["offered_qos_profiles"][0]["reliability"] == "reliable"
    assert topic["message_count"] == 20
    assert (bag / meta["relative_file_paths"][0]).is_file()
    assert (bag / bags.BASIS_FILENAME).is_file()
    assert not [p for p in bag.parent.iterdir() if p.name.startswith(".")]


def test_rosbags_read_back_is_bit_identical(bag, series):
    stamps_ns, cube = bags.read_opd_cube(bag)
    assert np.array_equal(cube, series.opd_cube_m())
    np.testing.assert_array_equal(stamps_ns, np.round(np.arange(20) * 1e9 / 400.0))
    _, first = next(bags.read_opd_frames(bag))
    assert first.pupil_id == "luvoir_a_32px"
    assert first.basis_id == "sample_b_pca"
    assert first.frame_index == 0


def test_mcap_read_back_is_bit_identical(bag, series):
    mcap_file = next(bag.glob("*.mcap"))
    with mcap_file.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert reader.get_header().profile == "ros2"
        decoded = list(reader.iter_decoded_messages(topics=[bags.OPD_TOPIC]))
    assert decoded[0][1].metadata["offered_qos_profiles"]
    assert decoded[0][0].encoding == "ros2msg"
    cube = np.stack([np.asarray(msg.opd_m, dtype=np.float64).reshape(32, 32)
                     for _, _, _, msg in decoded])
    assert np.array_equal(cube, series.opd_cube_m())
    assert [m.log_time for _, _, m, _ in decoded] == [round(k * 1e9 / 400.0) for k in range(20)]


def test_basis_travels_with_the_bag(bag, series):
    basis = bags.load_basis(bag)
    assert basis.basis_id == "sample_b_pca"
    assert basis.pupil_id == series.pupil.pupil_id
    assert basis.rate_hz == 400.0


def test_existing_path_refused(bag, series):
    with pytest.raises(FileExistsError):
        bags.write_opd_bag(bag, series, msg_dir=MSG_DIR)


class _FailingCube(np.ndarray):
    """A frame source that fails after the first chunk has been written."""

    def __getitem__(self, item):
        if isinstance(item, slice) and item.start:
            raise RuntimeError("disk full")
        return super().__getitem__(item)


def test_error_leaves_no_partial_bag(tmp_path):
    with pytest.raises(ValueError, match="rate_hz"):
        bags.write_opd_bag(tmp_path / "x", np.zeros((3, 8, 8)), rate_hz=0.0, pixel_scale_m=1.0,
                           pupil_id="p", msg_dir=MSG_DIR)
    with pytest.raises(RuntimeError, match="disk full"):
        bags.write_opd_bag(tmp_path / "y", np.zeros((300, 8, 8)).view(_FailingCube), rate_hz=400.0,
                           pixel_scale_m=1.0, pupil_id="p", msg_dir=MSG_DIR)
    assert list(tmp_path.iterdir()) == []


def test_msg_dir_errors_are_clear(tmp_path, monkeypatch):
    monkeypatch.delenv(bags.MSGS_DIR_ENV, raising=False)
    with pytest.raises(FileNotFoundError, match="OpdFrame.msg"):
        bags.find_msg_dir(tmp_path)
    monkeypatch.setenv(bags.MSGS_DIR_ENV, str(MSG_DIR))
    assert bags.find_msg_dir() == MSG_DIR
