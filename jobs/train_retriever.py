"""`ray job submit --working-dir . -- python jobs/train_retriever.py --config configs/train_retriever.yaml`"""

import sys

from mart_dist.cli import main

if __name__ == "__main__":
    sys.exit(main(["train-retriever", *sys.argv[1:]]))
