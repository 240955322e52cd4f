"""`ray job submit --working-dir . -- python jobs/evaluate.py --config configs/evaluate.yaml`"""

import sys

from mart_dist.cli import main

if __name__ == "__main__":
    sys.exit(main(["evaluate", *sys.argv[1:]]))
