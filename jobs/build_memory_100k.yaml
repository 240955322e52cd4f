# 100,000 train tasks (25,000 generated homes x 4) and a small test split: a memory at the scale
# generated homes allow. Built through the rollout pool: episodes land in shards as they finish (a
# rerun resumes per task), a lost node's tasks go back to the queue, and the memory table is written
# from the shards a window at a time (the driver never holds the split). Also the source of the
# 100,000 distractor homes of bench/stage1_scale.py (other seeds: no test home).
output_dir: runs/memory_100k
benchmark:
  seed: 100003
  train_scenes: 25000
  test_scenes: 10
  tasks_per_scene: 4
ray:
  num_cpus: 2
  num_actors: 2
store_images: true
