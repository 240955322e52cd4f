"""`ray job submit --working-dir . -- python jobs/reference_effect.py --config configs/reference_effect.yaml`"""

import sys

from mart_dist.cli import main

if __name__ == "__main__":
    sys.exit(main(["reference-effect", *sys.argv[1:]]))
