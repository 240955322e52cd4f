# Ray cluster launcher config (`ray up cluster.yaml`), then from the repo root:
#   ray job submit --address http://<head>:8265 --working-dir . -- python jobs/build_memory.py --config configs/build_memory.yaml
# Worker nodes install the package from the working directory that `ray job submit` uploads;
# the setup commands below install the same dependencies (torch first, then the package).
cluster_name: mart-dist
max_workers: 4
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    resources: {}
    node_config:
      InstanceType: m5.2xlarge
      ImageId: ami-0dd6adfad4ad37eec  # Deep Learning AMI (Ubuntu 22.04); replace per region
  cpu_workers:  # simulator actors (babyai) and planner rollouts
    min_workers: 0
    max_workers: 4
    resources: {}
    node_config:
      InstanceType: c6i.8xlarge
      ImageId: ami-0dd6adfad4ad37eec
  gpu_workers:  # AI2-THOR CloudRendering actors and retriever training
    min_workers: 0
    max_workers: 2
    resources: {}
    node_config:
      InstanceType: g5.2xlarge
      ImageId: ami-0dd6adfad4ad37eec

head_node_type: head

file_mounts:
  /home/ubuntu/mart-dist: .

setup_commands:
  - python3 -m pip install -U pip
  - python3 -m pip install "torch>=2.4,<2.15"
  - python3 -m pip install -e "/home/ubuntu/mart-dist[ai2thor]"

head_start_ray_commands:
  - ray stop
  - RAY_USAGE_STATS_ENABLED=0 ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - RAY_USAGE_STATS_ENABLED=0 ray start --address=$RAY_HEAD_IP:6379
