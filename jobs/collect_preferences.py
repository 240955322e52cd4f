"""`ray job submit --working-dir . -- python jobs/collect_preferences.py --config configs/collect_preferences.yaml`"""

import sys

from mart_dist.cli import main

if __name__ == "__main__":
    sys.exit(main(["collect-preferences", *sys.argv[1:]]))
