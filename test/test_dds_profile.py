"""The suite's Fast DDS profile (:func:`bsr_ros.qos.apply_dds_profile`).

References: the environment rules as documented; Fast DDS's own XML parser, in a real process
that publishes and receives a message with the profile, against a copy of the profile broken
on purpose (which the same check must catch).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import rosproc

from bsr_ros.qos import DDS_PROFILE, DDS_PROFILE_ENV, apply_dds_profile

ros_domain = rosproc.ros_domain  # fixture


def test_profile_is_set_only_where_nobody_chose() -> None:
    env: dict[str, str] = {}
    assert apply_dds_profile(env) == str(DDS_PROFILE)
    assert env == {DDS_PROFILE_ENV: str(DDS_PROFILE)}
    assert DDS_PROFILE.is_file()
    for preset in ({DDS_PROFILE_ENV: "/their/own.xml"}, {DDS_PROFILE_ENV: ""},
                   {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}, {"BSR_DDS_PROFILE": "0"}):
        env = dict(preset)
        assert apply_dds_profile(env) is None
        assert env == preset
    env = {"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}
    assert apply_dds_profile(env) == str(DDS_PROFILE)


_ROUND_TRIP = """
import time, rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Int32
rclpy.init()
node = rclpy.create_node("dds_profile_check")
qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
got = []
node.create_subscription(Int32, "dds_profile_check", lambda m: got.append(m.data), qos)
pub = node.create_publisher(Int32, "dds_profile_check", qos)
deadline = time.monotonic() + 10.0
while not got and time.monotonic() < deadline:
    pub.publish(Int32(data=7))
    rclpy.spin_once(node, timeout_sec=0.05)
print("received", got[:1])
"""


def _round_trip(profile: Path, ros_domain: dict[str, str]) -> subprocess.CompletedProcess:
    env = dict(ros_domain, **{DDS_PROFILE_ENV: str(profile)})
    return subprocess.run([sys.executable, "-c", _ROUND_TRIP], env=env, capture_output=True,
                          text=True, timeout=60)


def test_fast_dds_takes_the_profile_without_complaint(ros_domain, tmp_path) -> None:  # noqa: ANN001
    pytest.importorskip("rclpy")

    done = _round_trip(DDS_PROFILE, ros_domain)
    out = done.stdout + done.stderr  # Fast DDS logs its errors on stdout
    assert done.returncode == 0, out
    assert "received [7]" in done.stdout
    assert "XMLPARSER" not in out and "Error" not in out, out

    broken = tmp_path / "broken.xml"  # the check above must be able to fail
    broken.write_text(DDS_PROFILE.read_text().replace("</nanosec>", "</nanosecs>"))
    done = _round_trip(broken, ros_domain)
    assert "XMLPARSER" in done.stdout + done.stderr, done.stdout + done.stderr
