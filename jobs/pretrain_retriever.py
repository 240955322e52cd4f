"""`ray job submit --working-dir . -- python jobs/pretrain_retriever.py --config configs/pretrain_retriever.yaml`"""

import sys

from mart_dist.cli import main

if __name__ == "__main__":
    sys.exit(main(["pretrain-retriever", *sys.argv[1:]]))
