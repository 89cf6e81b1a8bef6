"""Bags as a hostile disk or user leaves them: flipped bytes, cuts, empty files, bad YAML.

Every case must end in either the right data (recovered from the complete chunks) or a
one-line error naming the file and what is wrong; never a traceback, never silently
different numbers. Recovery never writes into the bag it reads.
"""
import hashlib
import shutil
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Footer
from mcap.stream_reader import StreamReader

from eclips_analysis import analyze, runs
from eclips_analysis.recording import METADATA_FILENAME, RunRecorder, TopicSpec, qos_from_profile
from eclips_analysis.recovery import CorruptBagError, RecoveryError, check_mcap, recover_bag
from eclips_common.qos import LOOP_QOS

DM_COMMAND = "eclips_msgs/msg/DmCommand"
MODAL = "eclips_msgs/msg/ModalVector"
COMMAND_TOPIC = "/rtc/command"
NUM_FRAMES = 512
RATE_HZ = 256.0
NUM_MODES = 4
FRAMES_PER_CHUNK = 64                 # flushed by hand: 8 chunks of commands


def series():
    t = np.arange(NUM_FRAMES)[:, None] / RATE_HZ
    k = np.arange(1, NUM_MODES + 1)
    residual = 1e-12 * k * np.sin(2 * np.pi * 10.0 * k * t)
    disturbance = 1e-11 * k * np.sin(2 * np.pi * 2.0 * k * t)
    return residual, disturbance, residual + 0.2e-12


def write_command_run(path, *, safe_after=(), open_from=None, finish=True):
    """A run bag with the RTC's DmCommand as the loop now publishes it.

    A safe-state command (empty estimate, its truth set to 1 m so that using it shows)
    follows each frame in ``safe_after``; from frame ``open_from`` on the loop is open:
    each frame is answered by a flat safe-state command carrying its record.
    """
    recorder = RunRecorder(path, [TopicSpec(COMMAND_TOPIC, DM_COMMAND, qos_from_profile(LOOP_QOS))],
                           custom_data={"eclips.config_yaml": "rtc:\n  ros__parameters:\n    gain: 0.5\n"})
    recorder.open()
    ts = recorder.typestore
    cls, header, stamp = ts.types[DM_COMMAND], ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    residual, disturbance, estimate = series()
    counter = 0

    def offer(frame, values, estimate_m, truth, truth_d, safe):
        nonlocal counter
        t_ns = round(frame * 1e9 / RATE_HZ) + 1000 * counter
        msg = cls(header=header(stamp=stamp(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=""),
                  frame_index=counter, answers_frame_index=frame, exposure_end_s=frame / RATE_HZ,
                  basis_id="test_basis", space=cls.MODAL, values_m=values, safe_state=safe,
                  estimate_m=estimate_m, true_residual_m=truth, true_disturbance_m=truth_d,
                  pseudo_open_loop_m=np.zeros(0))
        recorder.offer(COMMAND_TOPIC, t_ns, ts.serialize_cdr(msg, DM_COMMAND))
        counter += 1

    for k in range(NUM_FRAMES):
        is_open = open_from is not None and k >= open_from
        offer(k, np.zeros(NUM_MODES) if is_open else -estimate[k], estimate[k], residual[k], disturbance[k], is_open)
        if k in safe_after:
            ones = np.ones(NUM_MODES)
            offer(k, np.zeros(NUM_MODES), np.zeros(0), ones, ones, True)
        if k % FRAMES_PER_CHUNK == FRAMES_PER_CHUNK - 1:
            recorder.flush()
    if finish:
        recorder.close()
    else:
        recorder._writer.storage.bio.close()       # killed: no summary, no metadata.yaml
    return path


@pytest.fixture(scope="module")
def finished_bag(tmp_path_factory):
    return write_command_run(tmp_path_factory.mktemp("bags") / "run")


@pytest.fixture
def bag(finished_bag, tmp_path):
    """A fresh copy of the finished bag, to damage."""
    return shutil.copytree(finished_bag, tmp_path / "run")


def mcap_of(bag):
    return bag / f"{bag.name}.mcap"


def chunk_spans(path):
    """(start, length) of every chunk record, from the summary, read by mcap itself."""
    with open(path, "rb") as stream:
        return [(c.chunk_start_offset, c.chunk_length) for c in make_reader(stream).get_summary().chunk_indexes]


def flip(path, offset, count=4):
    with open(path, "r+b") as stream:
        stream.seek(offset)
        data = stream.read(count)
        stream.seek(offset)
        stream.write(bytes(b ^ 0xFF for b in data))


def snapshot(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def analyse_cli(bag, out, capsys, *extra):
    """Exit status and the one line of stderr of eclips_analyze."""
    status = analyze.main([str(bag), "-o", str(out), *extra])
    err = capsys.readouterr().err.strip()
    assert "\n" not in err, err
    return status, err


# -- item 5: CRCs written and verified -----------------------------------------
def test_recorded_mcap_carries_crcs_that_mcap_itself_validates(finished_bag):
    check = check_mcap(mcap_of(finished_bag))
    assert check.chunks >= NUM_FRAMES // FRAMES_PER_CHUNK
    assert check.chunks_with_crc == check.chunks
    assert check.data_crc_verified and check.summary_crc_verified and not check.unfinished
    with open(mcap_of(finished_bag), "rb") as stream:
        assert sum(1 for _ in make_reader(stream, validate_crcs=True).iter_messages()) == NUM_FRAMES
    with open(mcap_of(finished_bag), "rb") as stream:
        records = list(StreamReader(stream, emit_chunks=True, validate_crcs=True).records)
    assert all(r.uncompressed_crc for r in records if isinstance(r, Chunk))
    [data_end] = [r for r in records if isinstance(r, DataEnd)]
    [footer] = [r for r in records if isinstance(r, Footer)]
    assert data_end.data_section_crc and footer.summary_crc


def test_flipped_bytes_in_chunks_are_refused_naming_the_file_and_the_chunk(bag, tmp_path, capsys):
    spans = chunk_spans(mcap_of(bag))
    rng = np.random.default_rng(5)
    # 19 places, as in the issue: 4 bytes each inside the chunks' compressed data.
    places = sorted(int(start + rng.integers(60, length - 4)) for start, length in
                    (spans[i] for i in rng.integers(0, len(spans), 19)))
    for place in places:
        flip(mcap_of(bag), place)
    first = max(start for start, _ in spans if start <= places[0])
    with pytest.raises(CorruptBagError, match=f"{mcap_of(bag)}: chunk at byte {first} is damaged"):
        runs.load_run(bag)
    status, err = analyse_cli(bag, tmp_path / "out", capsys)
    assert status == 2 and f"chunk at byte {first}" in err and str(mcap_of(bag)) in err


@pytest.mark.parametrize("fraction", np.linspace(0.0, 1.0, 23))
def test_a_flip_anywhere_is_refused_or_recovered_to_the_same_data(finished_bag, bag, fraction):
    size = mcap_of(bag).stat().st_size
    flip(mcap_of(bag), min(int(fraction * size), size - 4))
    try:
        run = runs.load_run(bag)
    except (CorruptBagError, runs.NotAnEclipsRun) as error:
        assert str(mcap_of(bag)) in str(error) and "\n" not in str(error)
        return
    # Only the summary and footer are rebuilt from the data: the data must be the original's.
    assert run.recovery is not None, "a damaged file was read as whole"
    original = runs.load_run(finished_bag)
    for role, record in original.records.items():
        np.testing.assert_array_equal(run.records[role].coefficients_m, record.coefficients_m)


# -- item 7: corrupt bags give one-line errors, recovery where data can be saved -------
def test_a_cut_bag_with_metadata_is_recovered_from_its_complete_chunks(bag, tmp_path, capsys):
    spans = chunk_spans(mcap_of(bag))
    with open(mcap_of(bag), "r+b") as stream:
        stream.truncate(spans[4][0] + spans[4][1] // 2)
    before = snapshot(bag)
    run = runs.load_run(bag)
    # The first chunk holds the schema and channel (flushed at open), then 64 frames a chunk.
    np.testing.assert_array_equal(run.records["residual"].frame_index, np.arange(3 * FRAMES_PER_CHUNK))
    assert "cut short" in run.recovery_reason and run.recovery.stopped_by
    assert run.custom_data["eclips.config_yaml"].startswith("rtc:")       # from the bag's metadata.yaml
    assert snapshot(bag) == before
    status, _ = analyse_cli(bag, tmp_path / "out", capsys)
    assert status == 0
    assert analyse_cli(bag, tmp_path / "out2", capsys, "--no-recover") == (
        2, f"eclips_analyze: {bag}: unfinished bag: {run.recovery_reason} (recovery disabled)")


def test_a_flipped_footer_is_recovered_not_a_memory_error(finished_bag, bag):
    size = mcap_of(bag).stat().st_size
    flip(mcap_of(bag), size - 8 - 29 + 9, 8)                   # the footer's summary_start
    run = runs.load_run(bag)
    assert "footer damaged" in run.recovery_reason
    original = runs.load_run(finished_bag)
    np.testing.assert_array_equal(run.records["residual"].coefficients_m,
                                  original.records["residual"].coefficients_m)


@pytest.mark.parametrize("damage, message", [
    ("empty_mcap", "empty file (0 bytes)"),
    ("not_mcap", "not an MCAP file"),
    ("bad_yaml", "metadata.yaml: not valid YAML at line 3"),
    ("empty_yaml", "metadata.yaml: not a rosbag2 metadata file"),
    ("yaml_list", "metadata.yaml: not a rosbag2 metadata file"),
    ("missing_mcap", "lists run.mcap, which is missing"),
])
def test_damaged_bags_give_one_line_naming_the_file(bag, tmp_path, capsys, damage, message):
    metadata = bag / METADATA_FILENAME
    if damage == "empty_mcap":
        mcap_of(bag).write_bytes(b"")
    elif damage == "not_mcap":
        mcap_of(bag).write_bytes(b"PK\x03\x04 a zip file")
    elif damage == "bad_yaml":
        metadata.write_text("rosbag2_bagfile_information:\n  version: [9\n")
    elif damage == "empty_yaml":
        metadata.write_text("")
    elif damage == "yaml_list":
        metadata.write_text("- 1\n- 2\n")
    else:
        mcap_of(bag).unlink()
    status, err = analyse_cli(bag, tmp_path / "out", capsys)
    assert status == 2 and message in err and str(bag) in err, err


def test_the_command_line_exits_non_zero_without_a_traceback(bag, tmp_path):
    mcap_of(bag).write_bytes(b"")
    result = subprocess.run([sys.executable, "-m", "eclips_analysis.analyze", str(bag), "-o", str(tmp_path)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip() == f"eclips_analyze: {mcap_of(bag)}: empty file (0 bytes)"


# -- item 6: recovery never writes into the folder it reads ----------------------
def test_recovery_writes_elsewhere_and_leaves_the_bag_as_it_was(tmp_path):
    bag = write_command_run(tmp_path / "killed", finish=False)
    before = snapshot(bag)
    run = runs.load_run(bag)
    assert snapshot(bag) == before and not (bag / METADATA_FILENAME).exists()
    assert run.records["residual"].frame_index.size == NUM_FRAMES
    assert not any(tmp_path.glob("killed.*"))                # the temporary copy is gone
    kept = runs.load_run(bag, recovered_dir=tmp_path / "keep")
    assert (tmp_path / "keep" / "killed" / METADATA_FILENAME).is_file()
    assert kept.recovery.path == str(tmp_path / "keep" / "killed")
    report = recover_bag(bag)
    assert report.path == str(tmp_path / "killed.recovered") and snapshot(bag) == before
    with pytest.raises(RecoveryError, match="exists already"):
        recover_bag(bag)


def test_recovery_on_an_unwritable_destination_names_it(tmp_path, capsys):
    bag = write_command_run(tmp_path / "killed", finish=False)
    blocker = tmp_path / "full"
    blocker.write_text("a file where the folder should go")
    status, err = analyse_cli(bag, tmp_path / "out", capsys, "--recovered-dir", str(blocker))
    assert status == 2 and "its recovered copy cannot be written to" in err and str(blocker) in err


# -- DmCommand series -------------------------------------------------------------
def test_series_come_from_dm_commands_without_the_safe_state_ones(tmp_path):
    bag = write_command_run(tmp_path / "run", safe_after=(10, 11, 300))
    run = runs.load_run(bag)
    residual, disturbance, estimate = series()
    expected = {"residual": residual, "disturbance": disturbance, "reconstructed": estimate}
    assert set(run.records) == set(expected)
    for role, values in expected.items():
        record = run.records[role]
        assert record.topic == COMMAND_TOPIC and record.basis_id == "test_basis"
        np.testing.assert_array_equal(record.frame_index, np.arange(NUM_FRAMES))
        np.testing.assert_allclose(record.time_s, np.arange(NUM_FRAMES) / RATE_HZ)
        np.testing.assert_array_equal(record.coefficients_m, values)
    out = tmp_path / "out"
    assert analyze.main([str(bag), "-o", str(out)]) == 0


def test_an_open_loop_keeps_its_record_through_the_flat_commands(tmp_path):
    run = runs.load_run(write_command_run(tmp_path / "run", safe_after=(5, 400), open_from=300))
    residual, _, estimate = series()
    np.testing.assert_array_equal(run.records["residual"].frame_index, np.arange(NUM_FRAMES))
    np.testing.assert_array_equal(run.records["residual"].coefficients_m, residual)
    np.testing.assert_array_equal(run.records["reconstructed"].coefficients_m, estimate)


def test_a_bag_with_neither_series_names_both_types(tmp_path, capsys):
    recorder = RunRecorder(tmp_path / "other", [TopicSpec("/x", "std_msgs/msg/String", qos_from_profile(LOOP_QOS))])
    with recorder:
        ts = recorder.typestore
        recorder.offer("/x", 1, ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    status, err = analyse_cli(tmp_path / "other", tmp_path / "out", capsys)
    assert status == 2 and f"no {DM_COMMAND} topic and no {MODAL} topic" in err and "/x [std_msgs/msg/String]" in err
