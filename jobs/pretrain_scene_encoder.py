"""`ray job submit --working-dir . -- python jobs/pretrain_scene_encoder.py --config configs/pretrain_scene_encoder.yaml`"""

import sys

from mart_dist.cli import main

if __name__ == "__main__":
    sys.exit(main(["pretrain-scene-encoder", *sys.argv[1:]]))
