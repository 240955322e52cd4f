"""`ray job submit --working-dir . -- python jobs/sweep_retriever.py --config configs/sweep_retriever.yaml`"""

import sys

from mart_dist.cli import main

if __name__ == "__main__":
    sys.exit(main(["sweep-retriever", *sys.argv[1:]]))
