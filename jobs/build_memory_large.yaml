# A larger train split (600 tasks, the default test split) for data-size studies of the re-ranker.
output_dir: runs/large
benchmark:
  seed: 0
  train_scenes: 150
  test_scenes: 40
  tasks_per_scene: 4
ray:
  num_cpus: 2
  num_actors: 2
store_images: true
