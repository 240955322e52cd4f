# Ray cluster launcher config for mart-dist:  ray up cluster.yaml
# Then, from the repo root on your laptop:
#   ray dashboard cluster.yaml            # forwards the dashboard to http://127.0.0.1:8265
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- \
#       mart pipeline --config jobs/pipeline.yaml
# Point output_dir / memory_dir at shared storage (/mnt/shared below: an NFS/EFS export mounted on
# every node), or set storage_uri (s3:// / gs://) as the run's durable copy. Validated against ray/autoscaler/ray-schema.json
# by tests/test_cluster.py.
#
# What to change: provider (type, region; gcp/azure work the same way), the instance types,
# the AMI (a Deep Learning AMI with NVIDIA drivers), max_workers, and the shared file system.
cluster_name: mart-dist
max_workers: 10
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2          # change: your region
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:                      # driver, MLflow store, Ray dashboard; runs no rollouts
    resources: {CPU: 0}
    node_config:
      InstanceType: m5.2xlarge
      ImageId: ami-0dd6adfad4ad37eec    # change: Deep Learning AMI (Ubuntu 22.04) of your region
  cpu_rollout:               # babyai rollout actors (ray.actor_num_cpus each) and the planner
    min_workers: 0
    max_workers: 6
    resources: {}
    node_config:
      InstanceType: c6i.8xlarge
      ImageId: ami-0dd6adfad4ad37eec
  gpu_rollout:               # AI2-THOR CloudRendering actors: set ray.actor_num_gpus (e.g. 0.25 = 4 Unity per GPU)
    min_workers: 0
    max_workers: 2
    resources: {thor: 1}
    node_config:
      InstanceType: g5.4xlarge
      ImageId: ami-0dd6adfad4ad37eec
  gpu_train:                 # Ray Train workers for the retriever (DeepSpeed ZeRO on 4 x A10G)
    min_workers: 0
    max_workers: 2
    resources: {}
    node_config:
      InstanceType: g5.12xlarge
      ImageId: ami-0dd6adfad4ad37eec

head_node_type: head

file_mounts:
  /home/ubuntu/mart-dist: .

setup_commands:
  # Vulkan for AI2-THOR CloudRendering (headless, no X server)
  - sudo apt-get update -y && sudo apt-get install -y libvulkan1 mesa-vulkan-drivers vulkan-tools
  - python3 -m pip install -U pip
  # torch first and pinned, from the CUDA index of the AMI's driver (here CUDA 12.8), then the package
  - python3 -m pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128
  - python3 -m pip install -e "/home/ubuntu/mart-dist[ai2thor,gpu]"
  # pre-fetch the AI2-THOR build once per node (~1 GB to ~/.ai2thor); harmless where no GPU is present
  - python3 -c "from ai2thor.controller import Controller; from ai2thor.platform import CloudRendering; Controller(platform=CloudRendering).stop()" || true
  # shared storage for memory, episodes, checkpoints and the MLflow store: an NFS/EFS export mounted
  # on every node (change fs-CHANGE-ME to your file system; `ray up` fails here until you do), or
  # drop this line and give pipelines storage_uri instead
  - sudo mkdir -p /mnt/shared && (mountpoint -q /mnt/shared || sudo mount -t nfs4 -o nfsvers=4.1 fs-CHANGE-ME.efs.us-west-2.amazonaws.com:/ /mnt/shared) && sudo chown ubuntu /mnt/shared

head_start_ray_commands:
  - ray stop
  - RAY_USAGE_STATS_ENABLED=0 ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - RAY_USAGE_STATS_ENABLED=0 ray start --address=$RAY_HEAD_IP:6379
