"""`ray job submit --working-dir . -- python jobs/pipeline.py --config configs/pipeline.yaml`"""

import sys

from mart_dist.cli import main

if __name__ == "__main__":
    sys.exit(main(["pipeline", *sys.argv[1:]]))
