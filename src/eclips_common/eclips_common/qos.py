"""Quality-of-service profiles of the loop topics.

Loop data is RELIABLE with a short history: a late frame must arrive late (and be
counted), not vanish. Telemetry tolerates loss.
"""
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.RELIABLE)
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                        reliability=ReliabilityPolicy.BEST_EFFORT)

TOPIC_OPD = "/telescope/opd"
TOPIC_WFS_IMAGE = "/wfs/image"
TOPIC_TRUE_RESIDUAL = "/wfs/true_residual"
TOPIC_RECONSTRUCTED = "/rtc/residual"
TOPIC_COMMAND = "/rtc/command"
TOPIC_DM_SURFACE = "/dm/surface"
TOPIC_STATUS = "/eclips/status"
