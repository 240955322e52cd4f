# The MLLM agent as a local HF model in each rollout actor (GPU nodes without an API): one GPU
# per actor, the same prompts as the API backend. model_path is a local copy of the checkpoint
# (no hub downloads at run time), e.g. `huggingface-cli download llava-hf/llava-v1.6-mistral-7b-hf
# --local-dir /models/llava-v1.6-mistral-7b-hf` on a machine with internet access.
memory_dir: runs/local
output_dir: runs/local/collect_local_vlm
split: train
plan: {references_per_task: 8, repeats: 4, strategy: stratified, seed: 0, max_tasks: 20}
episode: {horizon_per_subtask: 40}
policy: mllm
mllm:
  backend: local
  model_path: /models/llava-v1.6-mistral-7b-hf
  dtype: bfloat16
  max_tokens: 128
ray:
  num_cpus: 16
  num_actors: 4
  actor_num_cpus: 2
  actor_num_gpus: 1
mlflow: {enabled: true, experiment: mart-dist}
