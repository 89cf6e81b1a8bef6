"""Shared ROS plumbing of the ECLIPS nodes: numpy message fields, QoS, parameter declaration, domain isolation."""
