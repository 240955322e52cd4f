# The default pipeline on the realism variant of the benchmark (benchmark.room_colours: each
# room's floor colour fixed by the scene seed, as homes differ): a benchmark change, not a method
# change; every method runs on it. Compare with configs/pipeline.yaml.
output_dir: runs/pipeline_colours
ray: {num_cpus: 2, num_actors: 2}
build_memory:
  benchmark: {seed: 0, train_scenes: 50, test_scenes: 40, tasks_per_scene: 4, room_colours: true}
collect:
  plan: {references_per_task: 8, repeats: 4, strategy: retrieval, seed: 0}
  ray: {num_cpus: 2, num_actors: 2, actor_num_cpus: 1.0}
train:
  model: {backbone: llava, template: compact, max_milestone_images: 2, lora: {enabled: true, r: 16, alpha: 32, dropout: 0.0}}
  optim: {epochs: 16, lr: 5.0e-4, warmup_ratio: 0.05, scheduler: cosine, tasks_per_batch: 4, loss: listwise}
  distributed: {num_workers: 2, strategy: ddp}
evaluate:
  repeats: 5
  top_k: 8
  probe: {references_per_task: 8, repeats: 2, strategy: coverage, seed: 1}
  ray: {num_cpus: 2, num_actors: 2, actor_num_cpus: 1.0}
