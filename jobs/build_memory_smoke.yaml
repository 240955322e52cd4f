# A small benchmark for CI and quick checks.
output_dir: runs/smoke
benchmark:
  seed: 0
  train_scenes: 4
  test_scenes: 3
  tasks_per_scene: 3
ray:
  num_cpus: 2
  num_actors: 2
