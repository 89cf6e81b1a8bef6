"""Test harness: every test session runs on its own ROS domain, localhost only.

The domain id is locked for the session (eclips_common.isolation), so two test
runs on one machine, or a test run beside a loop, never see each other's topics.
"""
import os
import time

import pytest

from eclips_common.isolation import allocate_domain_id, isolated_environment

DOMAIN_ID = allocate_domain_id()
os.environ.update(isolated_environment(DOMAIN_ID))


@pytest.fixture
def ros_context():
    """A fresh rclpy context for one test, shut down afterwards."""
    import rclpy
    from rclpy.context import Context
    context = Context()
    rclpy.init(context=context)
    yield context
    context.try_shutdown()


@pytest.fixture
def spin_until(ros_context):
    """Spin nodes in-process until ``condition()`` holds or ``timeout_s`` passes.

    Returns whether the condition was met.
    """
    from rclpy.executors import SingleThreadedExecutor
    executors = []

    def spin(nodes, condition, timeout_s=20.0):
        executor = SingleThreadedExecutor(context=ros_context)
        executors.append(executor)
        for node in nodes:
            executor.add_node(node)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not condition():
            executor.spin_once(timeout_sec=0.05)
        return condition()

    yield spin
    for executor in executors:
        executor.shutdown()


@pytest.fixture
def private_domain():
    """A ROS domain of the test's own, and an rclpy context on it: (domain_id, context).

    For tests that start node processes on fixed topics: a node another test left
    subscribed on the session's domain would count as their matched reader.
    """
    import rclpy
    from rclpy.context import Context
    domain_id = allocate_domain_id()
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    yield domain_id, context
    context.try_shutdown()
