# jobs/pipeline.yaml on the grey benchmark (benchmark.room_colours: false): BabyAI rooms that
# look alike across homes. Kept to report every method on both variants of the benchmark; the
# scene encoder is pretrained on grey homes too (its stream takes this benchmark's rendering).
output_dir: runs/pipeline_grey
ray: {num_cpus: 2, num_actors: 2}
build_memory:
  benchmark: {seed: 0, train_scenes: 50, test_scenes: 40, tasks_per_scene: 4, room_colours: false}
scene_encoder: {seed: 0, steps: 600, batch_scenes: 48, images: all, regions: 3, eval_every: 200, final_distractors: [2000]}
# the re-ranker's pretraining on interaction with generated homes (issue 30): 200 homes of their own
# seed (no layout shared with a benchmark split), stage 1's candidates rolled out by the collect
# section's agent and plan, the measured SRs as Bradley-Terry labels; the rollouts are cached by
# config in runs/interaction/<hash>/ (grey homes here: the
# rendering is the benchmark's) and reused by every pipeline there
pretrain:
  labels: interaction
  benchmark: {seed: 1000003, train_scenes: 200, test_scenes: 1, tasks_per_scene: 4}
  model: {template: fused, use_images: false, lora: {enabled: false}, stage1_prior: true, no_reference_item: false}
  # small batches: an update every 2 tasks a worker (4 epochs of 8-task batches, 120 steps, left the
  # scorer at stage 1's order: epoch 0 was kept); the last epoch is kept, selection is the fine-tuning's
  optim: {epochs: 8, lr: 1.0e-3, warmup_ratio: 0.05, scheduler: cosine, tasks_per_batch: 2, loss: listwise,
          val_fraction: 0.1, select: last}
  distributed: {num_workers: 2, strategy: ddp}
collect:
  # stage 1's top-6 over the train memory plus 2 random others: the re-ranker's candidate sets
  plan: {references_per_task: 8, random_references: 2, repeats: 4, strategy: stage1, seed: 0}
  ray: {num_cpus: 2, num_actors: 2, actor_num_cpus: 1.0}
train:
  # stage 1's logit joins the score (q = w.h + b + a * s1 / tau, a learned from 1): the scorer learns
  # what stage 1 misses; abstention is stage 1's calibrated threshold, so no 'no reference' item
  # what stage 1 misses, from text in one spelling (fused: red_ball in the instruction and the milestones);
  # the eye is stage 1's logit (the tiny LLaVA's random ViT sees nothing: off). Fine-tuned from the
  # pretrained scorer; the epoch kept is the best on the whole validation memory (epoch 0 = stage 1's order)
  model: {backbone: llava, template: fused, use_images: false, lora: {enabled: true, r: 16, alpha: 32, dropout: 0.0},
          stage1_prior: true, no_reference_item: false}
  optim: {epochs: 16, lr: 5.0e-4, warmup_ratio: 0.05, scheduler: cosine, tasks_per_batch: 4, loss: listwise,
          select: val_novel_task_top1_probed_sr}
  distributed: {num_workers: 2, strategy: ddp}
evaluate:
  repeats: 5
  top_k: 8
  rerank_k: 8
  probe: {references_per_task: 8, repeats: 2, strategy: coverage, seed: 1}
  ray: {num_cpus: 2, num_actors: 2, actor_num_cpus: 1.0}
