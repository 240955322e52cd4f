# K=8 references x R=4 repeats (+ R no-reference episodes) for every train task.
memory_dir: runs/local
output_dir: runs/local/collect
split: train
plan:
  references_per_task: 8
  repeats: 4
  strategy: stratified
  same_scene_fraction: 0.5
  seed: 0
episode:
  horizon_per_subtask: 40
ray:
  num_cpus: 2
  num_actors: 2
  actor_num_cpus: 1.0
faults:
  step_timeout_s: 30
  episode_timeout_s: 600
  max_attempts: 3
  max_actor_deaths: 3
mlflow:
  enabled: true
  experiment: mart-dist
