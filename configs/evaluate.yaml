# Every method on the unseen test tasks of runs/local (after build-memory, collect-preferences and
# train-retriever there), 5 repeats per task, on 2 rollout actors.
memory_dir: runs/local
scorer_dir: runs/local/retriever/scorer
output_dir: runs/local/evaluation
repeats: 5
top_k: 8
probe: {references_per_task: 8, repeats: 2, strategy: coverage, seed: 1}
ray:
  num_cpus: 2
  num_actors: 2
