"""`ray job submit --working-dir . -- python jobs/build_memory.py --config configs/build_memory.yaml`"""

import sys

from mart_dist.cli import main

if __name__ == "__main__":
    sys.exit(main(["build-memory", *sys.argv[1:]]))
