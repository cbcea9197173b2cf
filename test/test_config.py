"""The committed parameter file is exactly what the nodes declare, and every node accepts it."""

from pathlib import Path

import pytest

pytest.importorskip("rclpy")

from bsr_model.config import load_ros_params  # noqa: E402
from bsr_ros.config_gen import HEADER, node_specs, render  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "config" / "sim.yaml"


def test_config_sim_yaml_is_generated_from_the_declared_parameters():
    assert CONFIG.read_text() == render(node_specs(), header=HEADER), (
        "config/sim.yaml is stale: run `python -m bsr_ros.config_gen > config/sim.yaml`")


@pytest.mark.parametrize("node", ["simulator", "localization", "trajectory_publisher",
                                  "controller", "thruster_driver"])
def test_every_declared_parameter_has_a_value_and_a_description(node):
    values = load_ros_params(CONFIG, node)
    specs = node_specs()
    for p in specs[node] + specs["/**"]:
        assert p.name in values, p.name
        assert p.description.strip(), p.name
