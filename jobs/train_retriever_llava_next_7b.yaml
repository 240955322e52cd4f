# The paper's retriever on a GPU cluster: llava-v1.6-mistral-7b + LoRA r16/alpha32, cosine, warmup 0.05,
# bf16, gradient checkpointing, DeepSpeed ZeRO-2. The weights are read from a directory fetched once
# (huggingface-cli download llava-hf/llava-v1.6-mistral-7b-hf --local-dir /shared/models/llava-v1.6-mistral-7b-hf);
# the memory comes from jobs/build_memory_ai2thor.yaml, the collection from a collect-preferences run on it.
memory_dir: /shared/mart/runs/thor
collect_dir: /shared/mart/runs/thor/collect
output_dir: /shared/mart/runs/thor/retriever
model:
  backbone: llava_next
  model_name_or_path: /shared/models/llava-v1.6-mistral-7b-hf
  template: paper
  max_milestone_images: 8
  max_length: 8192
  lora: {enabled: true, r: 16, alpha: 32, dropout: 0.05}
  train_projector: true
  dtype: bfloat16
  gradient_checkpointing: true
optim:
  epochs: 3
  lr: 2.0e-5
  projector_lr: 2.0e-5
  warmup_ratio: 0.05
  scheduler: cosine
  tasks_per_batch: 1
  loss: listwise
distributed:
  num_workers: 8
  use_gpu: true
  cpus_per_worker: 8
  strategy: deepspeed
  zero_stage: 2
ray:
  address: auto
mlflow:
  enabled: true
  tracking_uri: null   # MLFLOW_TRACKING_URI or a shared sqlite/server URI on clusters
