# One round of the paper's interactive loop (the scorer's top-2 over the whole train memory rolled
# out, training continued warm on all collections), on a pipeline of its own: the default
# benchmark, but another encoder (300 steps, one vector a view), the tiny LLaVA + LoRA scorer
# trained from scratch and no pretraining, so it is not jobs/pipeline.yaml plus a round. Its own
# output_dir: it shares only the caches beside it with the default run.
output_dir: runs/pipeline_rounds
ray: {num_cpus: 2, num_actors: 2}
rounds: 1
build_memory:
  benchmark: {seed: 0, train_scenes: 50, test_scenes: 40, tasks_per_scene: 4, room_colours: true}
scene_encoder: {seed: 0, steps: 300, batch_scenes: 48, images: all}
collect:
  plan: {references_per_task: 8, random_references: 2, repeats: 4, strategy: stage1, seed: 0}
  ray: {num_cpus: 2, num_actors: 2, actor_num_cpus: 1.0}
train:
  # stage 1's logit joins the score (q = w.h + b + a * s1 / tau, a learned from 1): the scorer learns
  # what stage 1 misses; abstention is stage 1's calibrated threshold, so no 'no reference' item
  model: {backbone: llava, template: compact, max_milestone_images: 2, lora: {enabled: true, r: 16, alpha: 32, dropout: 0.0},
          stage1_prior: true, no_reference_item: false}
  optim: {epochs: 16, lr: 5.0e-4, warmup_ratio: 0.05, scheduler: cosine, tasks_per_batch: 4, loss: listwise}
  distributed: {num_workers: 2, strategy: ddp}
evaluate:
  repeats: 5
  top_k: 8
  rerank_k: 8
  methods: [PA, RAP, Scene encoder, MART, MART+Abstain, Oracle]  # the ablation: what the round changes
  probe: {references_per_task: 8, repeats: 2, strategy: coverage, seed: 1}
  ray: {num_cpus: 2, num_actors: 2, actor_num_cpus: 1.0}
