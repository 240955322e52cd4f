# Pretraining for the room-colours variant of the benchmark (configs/pipeline_room_colours.yaml):
# the same generated scenes (seed 1000003, disjoint from the benchmark's) with room colours.
# Reproduce: mart pretrain-retriever --config configs/pretrain_retriever_room_colours.yaml
output_dir: runs/pretrain_colours
benchmark: {seed: 1000003, train_scenes: 400, test_scenes: 1, tasks_per_scene: 4, room_colours: true}
references_per_task: 8
model:
  template: compact
  max_milestone_images: 2
  lora: {enabled: false}
  no_reference_item: false
optim: {epochs: 4, lr: 1.0e-3, warmup_ratio: 0.05, scheduler: cosine, tasks_per_batch: 8, loss: listwise, val_fraction: 0.05}
distributed: {num_workers: 2, strategy: ddp}
ray: {num_cpus: 2, num_actors: 2}
