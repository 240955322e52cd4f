# The AI2-THOR expert memory that jobs/train_retriever_llava_next_7b.yaml trains on: the metadata
# planner over the tasks of jobs/ai2thor_tasks.yaml, on GPU rollout nodes (CloudRendering, a
# quarter of a GPU per actor). Needs an AI2-THOR build (cluster.yaml pre-fetches one); without one
# it stops with the message that says how to get it. Then collect-preferences on the same folder
# (memory_dir: /shared/mart/runs/thor, output_dir: /shared/mart/runs/thor/collect, policy: mllm).
output_dir: /shared/mart/runs/thor
env: ai2thor
ai2thor:
  tasks_file: jobs/ai2thor_tasks.yaml
  platform: CloudRendering
ray:
  address: auto
  num_actors: 8
  actor_num_cpus: 1.0
  actor_num_gpus: 0.25
store_images: true
