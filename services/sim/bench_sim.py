"""Emulator benchmark (steps per second); same as ``sbip bench sim``."""

import sys

from sbip_sim.bench import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
