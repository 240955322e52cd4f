# Pretraining of the local scorer on 400 generated scenes (seed 1000003: disjoint from the
# benchmark's), labelled by the generator (same scene and saw a target). Fine-tune from
# runs/pretrain/pretrain_retriever/scorer with model.init_from. Reproduce: mart pretrain-retriever --config jobs/pretrain_retriever.yaml
output_dir: runs/pretrain
benchmark: {seed: 1000003, train_scenes: 400, test_scenes: 1, tasks_per_scene: 4}
references_per_task: 8
model:
  template: compact
  max_milestone_images: 2
  lora: {enabled: false}
  no_reference_item: false
optim: {epochs: 4, lr: 1.0e-3, warmup_ratio: 0.05, scheduler: cosine, tasks_per_batch: 8, loss: listwise, val_fraction: 0.05}
distributed: {num_workers: 2, strategy: ddp}
ray: {num_cpus: 2, num_actors: 2}
