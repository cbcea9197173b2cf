#!/usr/bin/env python3
"""Launch the whole BSR suite in simulation (same as ``bsr-launch sim``)."""

import sys

from bsr_ros.launcher import main

if __name__ == "__main__":
    sys.exit(main(["sim", *sys.argv[1:]]))
