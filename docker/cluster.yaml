# Ray cluster launcher config for a cloud (AWS shown; see Ray's cluster-launcher docs for GCP/Azure):
#   ray up docker/cluster.yaml
#   ray job submit --address http://<head>:8265 --runtime-env-json "$(python -m workers.runtime_env)" -- \
#       tmcl sweep paper --env halfcheetah --preset paper --tracking-uri http://<mlflow-host>:5000 \
#       --storage-path s3://<bucket>/tmcl
# The image is this repository's docker/Dockerfile built with VARIANT=-gpu and pushed to your registry.
# Ray's launcher detects the NVIDIA runtime on GPU nodes and starts the container with the GPUs.
cluster_name: tmcl
max_workers: 8
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

docker:
  image: your-registry/tmcl-platform:gpu  # docker build -f docker/Dockerfile --build-arg VARIANT=-gpu
  container_name: tmcl
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - --env MUJOCO_GL=egl

available_node_types:
  head:
    # the head runs the job's driver and the sweep's processes, no trial (CPU 0 keeps them off it)
    resources: {"CPU": 0}
    node_config:
      InstanceType: m6i.2xlarge
      ImageId: latest_dlami
  gpu-worker:
    # one trial per node: its learner and workers share the GPU (run.learner_gpus / run.worker_gpus)
    min_workers: 0
    max_workers: 8
    resources: {"CPU": 4, "GPU": 1}
    node_config:
      InstanceType: g5.xlarge  # 4 vCPUs, 1 NVIDIA A10G
      ImageId: latest_dlami

head_node_type: head

head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379
