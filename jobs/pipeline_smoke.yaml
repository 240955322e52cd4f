# CI / first look: the whole pipeline on a tiny benchmark in about 2 minutes on 2 cores.
output_dir: runs/pipeline_smoke
ray: {num_cpus: 2, num_actors: 2, actor_num_cpus: 0.5}
rounds: 1  # one round of the interactive loop (the scorer's top-2 rolled out, training continued warm)
build_memory:
  benchmark: {seed: 0, train_scenes: 6, test_scenes: 2, tasks_per_scene: 3, room_colours: true}
  store_images: true
# a short pretraining on a small stream (cached: trained once, then reused)
scene_encoder: {steps: 40, batch_scenes: 8, window_chunks: 4, steps_per_chunk: 10, eval_every: 20, eval_scenes: 8, benchmark: {train_scenes: 8}}
collect:
  plan: {references_per_task: 4, random_references: 1, repeats: 2, strategy: stage1, seed: 0}
train:
  model:
    local: {hidden: 32, intermediate: 64, layers: 1}
    max_milestone_images: 1
    stage1_prior: true
    no_reference_item: false
  optim: {epochs: 2, tasks_per_batch: 2, val_fraction: 0.34}
  distributed: {num_workers: 2, cpus_per_worker: 0.5}
evaluate:
  repeats: 2
  top_k: 3
  rerank_k: 3
  probe: {references_per_task: 3, repeats: 1, strategy: coverage, seed: 1}
