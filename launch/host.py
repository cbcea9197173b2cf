#!/usr/bin/env python3
"""Host PC side of the pool deployment: camera, localization, trajectory publisher.

Same as ``bsr-launch host`` (see ``bsr_ros.launch_hw`` and ``docs/deployment.md``), e.g.
``launch/host.py --peer <robot address> --trajectory pool_square --speed 0.2``.
"""

import sys

from bsr_ros.launch_hw import main

if __name__ == "__main__":
    sys.exit(main(["host", *sys.argv[1:]]))
