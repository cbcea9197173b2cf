#!/usr/bin/env python3
"""Robot (Jetson) side of the pool deployment: controller, thruster driver on the serial link.

Same as ``bsr-launch robot`` (see ``bsr_ros.launch_hw`` and ``docs/deployment.md``), e.g.
``launch/robot.py --peer <host address> --trajectory pool_square``; ``--sim-robot`` runs the
simulator in place of the hardware.
"""

import sys

from bsr_ros.launch_hw import main

if __name__ == "__main__":
    sys.exit(main(["robot", *sys.argv[1:]]))
