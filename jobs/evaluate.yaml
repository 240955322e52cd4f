# Every method on the unseen test tasks of runs/local (after build-memory, pretrain-scene-encoder,
# collect-preferences and train-retriever there), 5 repeats per task, on 2 rollout actors.
memory_dir: runs/local
scorer_dir: runs/local/retriever/scorer
scene_encoder: runs/local/scene_encoder   # stage 1: the Scene encoder method and two-stage MART's candidates
abstain_calibration_dir: runs/local/collect   # MART+Abstain's threshold, from the train tasks' SR
rerank_k: 8
output_dir: runs/local/evaluation
repeats: 5
top_k: 8
probe: {references_per_task: 8, repeats: 2, strategy: coverage, seed: 1}
ray:
  num_cpus: 2
  num_actors: 2
