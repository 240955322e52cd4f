# The paper's MLLM agent on the embedded benchmark through GPT-4o: planning + self-reflection,
# success detection by the model (recorded success stays the verifier's), the MLLM trajectory
# abstraction. 20 train tasks x (K=8 references + 1 none) x R=4 = 720 episodes: run
# `mart collect-preferences --config jobs/collect_preferences_gpt4o.yaml --dry-run` first.
# The key comes from $OPENAI_API_KEY only (never from this file, logs or MLflow).
memory_dir: runs/local
output_dir: runs/local/collect_gpt4o
split: train
plan: {references_per_task: 8, repeats: 4, strategy: stratified, seed: 0, max_tasks: 20}
episode: {horizon_per_subtask: 40}
policy: mllm
abstraction: mllm
mllm:
  base_url: https://api.openai.com/v1
  model: gpt-4o-2024-05-13
  api_key_env: OPENAI_API_KEY
  timeout_s: 60
  max_retries: 5
  max_requests: 20000        # per actor: a runaway loop stops here (its episodes become infra errors)
  temperature: 0.0
  max_tokens: 256
  image_detail: low          # BabyAI's views are small: 85 tokens an image instead of 255
  tokens_per_image: 85
  success_detection: mllm
ray:
  num_cpus: 2
  num_actors: 8              # API-bound: many light actors
  actor_num_cpus: 0.25
mlflow: {enabled: true, experiment: mart-dist}
