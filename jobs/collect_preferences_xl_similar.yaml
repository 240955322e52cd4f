# Like collect_preferences.yaml, with half the other-scene references chosen by instruction
# similarity: the trap pairs (same instruction, other scene) a retriever must learn to rank low.
memory_dir: runs/xl
output_dir: runs/xl/collect_similar
split: train
plan:
  references_per_task: 8
  repeats: 4
  strategy: stratified_similar
  same_scene_fraction: 0.5
  seed: 0
ray:
  num_cpus: 2
  num_actors: 2
  actor_num_cpus: 1.0
