# Expert memory of the default embedded benchmark (200 train / 160 test tasks).
output_dir: runs/local
benchmark:
  seed: 0
  train_scenes: 50
  test_scenes: 40
  tasks_per_scene: 4
planner:
  max_steps: 256
ray:
  num_cpus: 2
  num_actors: 2
  actor_num_cpus: 0.5
store_images: true
