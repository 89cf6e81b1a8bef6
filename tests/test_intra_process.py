"""Intra-process delivery (eclips_common.intra): direct calls in order, never nested, one callback at a time."""
import threading
import time

import pytest

from eclips_common.intra import IntraProcessBus


class FakeNode:
    def __init__(self):
        self.destroyed = []

    def destroy_subscription(self, subscription):
        self.destroyed.append(subscription)


def direct_bus(*topics):
    bus = IntraProcessBus()
    for topic in topics:
        bus.advertise(topic)
    return bus


def test_only_topics_published_and_read_in_the_process_go_direct_and_lose_their_dds_readers():
    node = FakeNode()
    bus = direct_bus("/a", "/b")
    bus.subscribe("/a", lambda data: None, node, "sub_a")
    bus.subscribe("/c", lambda data: None, node, "sub_c")   # published in another process
    assert bus.seal(direct=True) == ["/a"]
    assert node.destroyed == ["sub_a"]
    assert (bus.readers("/a"), bus.readers("/b"), bus.readers("/c")) == (1, 0, 0)


def test_a_bus_sealed_for_dds_delivers_nothing_and_keeps_every_subscription():
    node, got = FakeNode(), []
    bus = direct_bus("/a")
    bus.subscribe("/a", got.append, node, "sub_a")
    assert bus.seal(direct=False) == []
    bus.deliver("/a", b"x")
    assert (got, node.destroyed, bus.readers("/a")) == ([], [], 0)


def test_publishers_and_readers_after_the_seal_are_refused_by_topic():
    bus = direct_bus()
    bus.seal(direct=True)
    with pytest.raises(RuntimeError, match="/late: .* sealed"):
        bus.subscribe("/late", lambda data: None)
    with pytest.raises(RuntimeError, match="/late: .* sealed"):
        bus.advertise("/late")


def test_a_message_published_in_a_callback_is_delivered_after_it_in_publication_order():
    bus = direct_bus("/image", "/command")
    log = []

    def wfs(data):
        log.append(("wfs in", data))
        bus.deliver("/command", data + b"-cmd")
        log.append(("wfs out", data))

    bus.subscribe("/image", wfs)
    bus.subscribe("/image", lambda data: log.append(("recorder", data)))
    bus.subscribe("/command", lambda data: log.append(("dm", data)))
    bus.seal(direct=True)
    bus.deliver("/image", b"k")
    # Every reader of the image first, then the command its first reader published.
    assert log == [("wfs in", b"k"), ("wfs out", b"k"), ("recorder", b"k"), ("dm", b"k-cmd")]


def test_a_chain_of_ten_thousand_frames_is_a_loop_not_a_recursion():
    bus = direct_bus("/frame")
    seen = []

    def next_frame(data):
        k = int(data)
        seen.append(k)
        if k < 10_000:
            bus.deliver("/frame", str(k + 1).encode())

    bus.subscribe("/frame", next_frame)
    bus.seal(direct=True)
    bus.deliver("/frame", b"0")
    assert seen == list(range(10_001))


def test_a_failing_reader_breaks_its_chain_only_and_the_next_delivery_works():
    bus = direct_bus("/a", "/b")
    got = []

    def fails(data):
        bus.deliver("/b", data)
        raise ValueError("bad frame")

    bus.subscribe("/a", fails)
    bus.subscribe("/b", got.append)
    bus.seal(direct=True)
    with pytest.raises(ValueError, match="bad frame"):
        bus.deliver("/a", b"1")
    assert got == []               # queued behind the failure, dropped with it
    bus.deliver("/b", b"2")        # not queued behind a chain that is over
    assert got == [b"2"]


def test_deliveries_and_serialized_callbacks_of_two_threads_never_overlap():
    bus = direct_bus("/a")
    inside, overlaps = [], []

    def slow(_):
        inside.append(1)
        if len(inside) > 1:
            overlaps.append(len(inside))
        time.sleep(0.002)
        inside.pop()

    bus.subscribe("/a", slow)
    bus.seal(direct=True)
    timer_callback = bus.serialized(slow)
    threads = [threading.Thread(target=lambda: [bus.deliver("/a", b"x") for _ in range(30)]),
               threading.Thread(target=lambda: [timer_callback(None) for _ in range(30)])]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert overlaps == []


class FakeDdsPublisher:
    def __init__(self, remote_readers):
        self.remote_readers = remote_readers
        self.published = []

    def publish(self, data):
        self.published.append(data)

    def get_subscription_count(self):
        return self.remote_readers


class FakeRosNode:
    def __init__(self, remote_readers):
        self.dds = FakeDdsPublisher(remote_readers)

    def create_publisher(self, msg_type, topic, qos):
        return self.dds


@pytest.mark.parametrize("remote_readers", [0, 1])
def test_a_publisher_marks_its_send_before_its_direct_readers_work_and_uses_dds_only_for_remote_readers(
        remote_readers):
    from rclpy.qos import QoSProfile

    from eclips_common import intra
    from eclips_common.wire import WirePublisher
    from eclips_msgs.msg import DmCommand

    bus = intra.install()
    try:
        node = FakeRosNode(remote_readers)
        pub = WirePublisher(node, DmCommand, "/rtc/command", QoSProfile(depth=10))
        entered_s = []

        def slow_reader(message):
            entered_s.append(time.time())
            got.append(message)
            time.sleep(0.02)

        got = []
        record = WirePublisher(FakeRosNode(1), DmCommand, "/record/x", QoSProfile(depth=10))
        bus.subscribe("/rtc/command", slow_reader)
        bus.seal(direct=True)
        pub.publish({"frame_index": 7})
        returned_s = time.time()
        sent_at_s, direct_readers_s = pub.sent_at_s, pub.direct_readers_s
        pub.publish({"frame_index": 8}, also=record)
    finally:
        intra.uninstall()
    # The hop timings read sent_at_s: it must not include the reader's 20 ms; the
    # publisher's processing time leaves out direct_readers_s, which holds them.
    assert sent_at_s <= entered_s[0] and returned_s - sent_at_s >= 0.02
    assert 0.02 <= direct_readers_s <= returned_s - sent_at_s
    # The reader in the process is handed values, not bytes; bytes are made only for DDS and the record.
    assert [message["frame_index"] for message in got] == [7, 8]
    assert node.dds.published == [pub.codec.encode({"frame_index": k}) for k in (7, 8)][:2 * remote_readers]
    assert record.publisher.published == [pub.codec.encode({"frame_index": 8})]
