"""``python -m hdca_farm.probe ENV_ID``: describe an environment as JSON for the supervisor."""

import sys

from .envs import probe_main

if __name__ == "__main__":
    sys.exit(probe_main(sys.argv[1:]))
