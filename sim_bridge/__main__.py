"""``python -m sim_bridge ...``: the same as ``offboard sim ...``."""

import argparse
import sys

from sim_bridge.cli import add_arguments, run

if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m sim_bridge", description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
