# The default pipeline on a Ray cluster (cluster.yaml): jobs/pipeline.yaml's stages and settings,
# its folder on the shared file system every node mounts (/mnt/shared) and the cluster's Ray. The
# sections keep the default's actors; raise their ray.num_actors to spread the rollouts over the
# cluster's nodes. Submit from the repo root:
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- mart pipeline --config jobs/pipeline_cluster.yaml
output_dir: /mnt/shared/runs/pipeline
ray: {address: auto, num_actors: 2}
build_memory:
  benchmark: {seed: 0, train_scenes: 50, test_scenes: 40, tasks_per_scene: 4, room_colours: true}
scene_encoder: {seed: 0, steps: 600, batch_scenes: 48, images: all, regions: 3, eval_every: 200, final_distractors: [2000]}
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
