"""Shared ROS 2 plumbing for the BSR nodes.

Modules:

``params``
    Declare a node's :class:`bsr_model.config.Param` specs as ROS parameters (with
    descriptors and ranges), validate them, refuse unknown overrides.
``node_main``
    The one ``main()`` pattern every node uses (:func:`bsr_ros.node_main.run`).
``qos``
    The QoS profiles of the topic contract (latched references, reliable sensors/commands).
``convert``
    yaw <-> quaternion, stamp <-> seconds, builders for Odometry, Path, diagnostics.
``procs``
    ROS-free subprocess helpers for launchers and tests (start, wait ready, stop, report).

Nothing here imports rclpy at import time: the ROS message and client libraries are imported
inside the functions that need them, so ``import bsr_ros.procs`` works on a machine without
ROS 2.
"""
