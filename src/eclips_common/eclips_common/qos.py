"""Quality-of-service profiles of the loop topics.

Loop data is RELIABLE with a history of 100 messages (1 s at 100 Hz, 0.1 s at
1 kHz): a reader stalled by CPU contention on two cores catches up late (and counts
it) instead of losing frames the writer's history no longer holds. Telemetry is reliable too: the last status a node sends as
it stops carries its final counters.
"""
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE)
# Vectors (modal coefficients, commands) keep 1000 (1 s at 1 kHz) in the writer's
# history: a reliable KEEP_LAST writer overwrites samples a stalled reader (the
# recorder flushing a chunk) has not acknowledged yet, and with 100 the recorder
# lost ~0.03 % of them at 1 kHz (benchmarks/bench_recorder.py). 1000 of them is
# under 1 MB.
VECTOR_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                        reliability=ReliabilityPolicy.RELIABLE)
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                        reliability=ReliabilityPolicy.RELIABLE)

TOPIC_OPD = "/telescope/opd"
TOPIC_WFS_IMAGE = "/wfs/image"
TOPIC_TRUE_RESIDUAL = "/wfs/true_residual"
TOPIC_TRUE_DISTURBANCE = "/wfs/true_disturbance"
TOPIC_RECONSTRUCTED = "/rtc/residual"
TOPIC_COMMAND = "/rtc/command"
TOPIC_DM_SURFACE = "/dm/surface"
TOPIC_STATUS = "/eclips/status"
#: Loop events (eclips_msgs/LoopEvent): frame gaps, silent or restarted nodes, write failures.
TOPIC_EVENTS = "/eclips/events"

#: Every loop topic with its eclips_msgs type and whether it carries full frames
#: (large: recorded decimated) or vectors (small: recorded at full rate).
LOOP_TOPICS = {
    TOPIC_OPD: ("eclips_msgs/msg/OpdFrame", "large"),
    TOPIC_WFS_IMAGE: ("eclips_msgs/msg/WfsFrame", "large"),
    TOPIC_DM_SURFACE: ("eclips_msgs/msg/DmSurface", "large"),
    TOPIC_TRUE_RESIDUAL: ("eclips_msgs/msg/ModalVector", "small"),
    TOPIC_TRUE_DISTURBANCE: ("eclips_msgs/msg/ModalVector", "small"),
    TOPIC_RECONSTRUCTED: ("eclips_msgs/msg/ModalVector", "small"),
    TOPIC_COMMAND: ("eclips_msgs/msg/DmCommand", "small"),
    TOPIC_STATUS: ("eclips_msgs/msg/LoopStatus", "small"),
    TOPIC_EVENTS: ("eclips_msgs/msg/LoopEvent", "small"),
}
