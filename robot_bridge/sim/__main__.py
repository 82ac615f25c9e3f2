"""``python -m robot_bridge.sim``: run the simulated Fetch (same arguments as ``hrt1 sim-robot``)."""
import sys

from .cli import main

if __name__ == "__main__":  # the guard matters: the camera worker is spawned and re-imports this
    sys.exit(main())
