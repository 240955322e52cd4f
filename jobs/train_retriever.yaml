# train-retriever on its own, on runs/local's collection: the LLaVA scorer's architecture at a tiny
# size built from config (CPU; train_retriever_llava_next_7b.yaml is the GPU one with real weights),
# LoRA on its language model's attention, stage 1's logit in its score, listwise Bradley-Terry over
# each task's unique references, 2 CPU workers (DDP, gloo).
memory_dir: runs/local
collect_dir: runs/local/collect
output_dir: runs/local/retriever
scene_encoder: runs/local/scene_encoder   # model.stage1_prior: pretrain-scene-encoder's output
model:
  backbone: llava
  model_name_or_path: null      # a hub id or directory selects real weights (see train_retriever_llava_next_7b.yaml)
  template: compact
  max_milestone_images: 2
  stage1_prior: true          # stage 1's logit joins the score: a * s1 / tau, a learned from 1
  no_reference_item: false    # abstention is stage 1's calibrated threshold (evaluate's abstain_calibration_dir)
  lora: {enabled: true, r: 16, alpha: 32, dropout: 0.0}
optim:
  epochs: 16
  lr: 5.0e-4
  warmup_ratio: 0.05
  scheduler: cosine
  tasks_per_batch: 4
  loss: listwise
distributed:
  num_workers: 2
  strategy: ddp
ray:
  num_cpus: 2
mlflow:
  enabled: true
