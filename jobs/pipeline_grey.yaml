# jobs/pipeline.yaml on the grey benchmark (benchmark.room_colours: false): BabyAI rooms that
# look alike across homes. Kept to report every method on both variants of the benchmark; the
# scene encoder is pretrained on grey homes too (its stream takes this benchmark's rendering).
output_dir: runs/pipeline_grey
ray: {num_cpus: 2, num_actors: 2}
build_memory:
  benchmark: {seed: 0, train_scenes: 50, test_scenes: 40, tasks_per_scene: 4, room_colours: false}
scene_encoder: {seed: 0, steps: 600, batch_scenes: 48, images: all, regions: 3, eval_every: 200, final_distractors: [2000]}
# the re-ranker's pretraining on interaction with generated homes: 200 homes of their own seed (no
# layout shared with a benchmark split), stage 1's candidates rolled out by the collect section's
# agent and plan, the measured SRs as Bradley-Terry labels; the rollouts are cached by config in
# runs/interaction/<hash>/ and the scorer beside them. The scorer this config pretrains (grey's own
# stage 1 and rendering make their own interaction) ships with the package, as the coloured
# default's does, so a fresh clone collects and trains nothing here either.
# The scorer: frozen pretrained towers (all-MiniLM-L6-v2 for text, stage 1's logit) and a trained
# cross-attention fusion (model.backbone text_fusion); trained on the pairs among stage 1's top 6
# (what it re-ranks), kept at the epoch best on val_pick_sr (epoch 0: stage 1's order)
pretrain:
  labels: interaction
  benchmark: {seed: 1000003, train_scenes: 200, test_scenes: 1, tasks_per_scene: 4}
  model: {backbone: text_fusion, template: fusion, use_images: false, lora: {enabled: false}, stage1_prior: true,
          no_reference_item: false}
  optim: {epochs: 4, lr: 1.0e-4, warmup_ratio: 0.05, scheduler: cosine, tasks_per_batch: 8, loss: listwise,
          val_fraction: 0.25, pairs_within_stage1_top: 6, select: val_pick_sr}
  distributed: {num_workers: 2, strategy: ddp}
collect:
  # stage 1's top-6 over the train memory plus 2 random others: the re-ranker's candidate sets
  plan: {references_per_task: 8, random_references: 2, repeats: 4, strategy: stage1, seed: 0}
  ray: {num_cpus: 2, num_actors: 2, actor_num_cpus: 1.0}
train:
  # fine-tuned from the pretrained scorer on the benchmark's own collection, the same input and pairs;
  # abstention is stage 1's calibrated threshold, so no 'no reference' item
  model: {backbone: text_fusion, template: fusion, use_images: false, lora: {enabled: false}, stage1_prior: true,
          no_reference_item: false}
  optim: {epochs: 4, lr: 1.0e-4, warmup_ratio: 0.05, scheduler: cosine, tasks_per_batch: 4, loss: listwise,
          pairs_within_stage1_top: 6, select: val_pick_sr}
  distributed: {num_workers: 2, strategy: ddp}
evaluate:
  repeats: 5
  top_k: 8
  rerank_k: 8
  probe: {references_per_task: 8, repeats: 2, strategy: coverage, seed: 1}
  ray: {num_cpus: 2, num_actors: 2, actor_num_cpus: 1.0}
