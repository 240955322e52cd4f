# The default pipeline's re-ranker pretraining as a job of its own (what jobs/pipeline.yaml's
# pretrain section runs): stage 1's candidates on 200 generated homes rolled out by the collection's
# agent (28,800 episodes, cached in runs/interaction/<hash>/), then the text_fusion scorer trained on
# their SRs. Its result ships with the package (mart_dist/assets/scorers/<hash>-<hash>/); reproduce it:
#   mart pretrain-retriever --config jobs/pretrain_retriever_interaction.yaml
output_dir: runs/pretrain_interaction
labels: interaction
cache_dir: runs/interaction
scene_encoder: mart_dist/assets/scene_encoders/62de5e5154f14b12   # the default pipeline's stage 1
benchmark: {seed: 1000003, train_scenes: 200, test_scenes: 1, tasks_per_scene: 4, room_colours: true}
collect:
  plan: {references_per_task: 8, random_references: 2, repeats: 4, strategy: stage1, seed: 0}
  ray: {num_cpus: 2, num_actors: 2, actor_num_cpus: 1.0}
model: {backbone: text_fusion, template: fusion, use_images: false, lora: {enabled: false}, stage1_prior: true,
        no_reference_item: false}
optim: {epochs: 4, lr: 1.0e-4, warmup_ratio: 0.05, scheduler: cosine, tasks_per_batch: 8, loss: listwise,
        val_fraction: 0.25, pairs_within_stage1_top: 6, select: val_pick_sr}
distributed: {num_workers: 2, strategy: ddp}
ray: {num_cpus: 2, num_actors: 2}
