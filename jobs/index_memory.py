"""`ray job submit --working-dir . -- python jobs/index_memory.py --config configs/index_memory.yaml`"""

import sys

from mart_dist.cli import main

if __name__ == "__main__":
    sys.exit(main(["index-memory", *sys.argv[1:]]))
