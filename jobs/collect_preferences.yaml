# K=8 references x R=4 repeats (+ R no-reference episodes) for every train task: stage 1's top-6
# over the train memory plus 2 random others (the candidate sets the re-ranker will face).
memory_dir: runs/local
scene_encoder: runs/local/scene_encoder
output_dir: runs/local/collect
split: train
plan:
  references_per_task: 8
  repeats: 4
  strategy: stage1
  random_references: 2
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
