"""``python -m sim_bridge``: the simulated MAVLink vehicle (same as ``ewr sim``)."""

import sys

from sim_bridge.cli.sim import main

if __name__ == "__main__":
    sys.exit(main())
