# Every method with the MLLM agent served by vLLM on the cluster, e.g.
#   vllm serve llava-hf/llava-v1.6-mistral-7b-hf --port 8000 --max-model-len 8192 --limit-mm-per-prompt '{"image": 16}'
# (a keyless server: api_key_env null). Run after the pipeline's first three stages in runs/pipeline.
memory_dir: runs/pipeline
scorer_dir: runs/pipeline/retriever/scorer
output_dir: runs/pipeline/evaluation_vllm
repeats: 5
max_tasks: 40
probe: {references_per_task: 8, repeats: 2, strategy: coverage, seed: 1}
policy: mllm
abstraction: mllm
mllm:
  base_url: http://vllm-head:8000/v1
  model: llava-hf/llava-v1.6-mistral-7b-hf
  api_key_env: null
  max_tokens: 256
  success_detection: mllm
ray: {num_cpus: 2, num_actors: 8, actor_num_cpus: 0.25}
