# A Ray cluster on AWS for a paper reproduction: a CPU head that runs the jobs' drivers, and GPU workers the autoscaler adds when a sweep asks for them and ends when idle (none kept up): spot
# first, on-demand where no spot node can be had. The head ends itself once idle (idle_stop below).
# docs/cluster.md walks through it from zero. `docker/aws/setup.py up` creates what this file names (the
# security group, the roles, the registry, the tracking server's CA certificate in the bucket) and what it
# does not (the tracking server on an instance of its own, its database, its secrets), and prints the values to put at the
# places marked EDIT (each value starting with REPLACE_ME must go). Then check the file before `ray up`:
#   python -m sweeps.cluster_file docker/cluster.yaml        # refuses what is left to edit, and a mismatch
#   ray up docker/cluster.yaml
# The client needs boto3 for Ray's AWS provider (`make setup` installs it, at the image's version).
cluster_name: tmcl
# at most this many workers in all (the quota step, `setup.py quota`, asks for what these need)
max_workers: 4
upscaling_speed: 1.0
# a worker with nothing scheduled on it for this long is ended: nothing bills for GPUs while idle
idle_timeout_minutes: 10

provider:
  type: aws
  # EDIT: your region, written here only (the nodes read theirs from the instance metadata; the checker
  # refuses a registry or an AMI of another region)
  region: us-west-2
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

docker:
  # EDIT: the images of this checkout (docker/Dockerfile) in your registry, by tag or digest: the CPU one
  # for the head (no trial runs there), the GPU one (VARIANT=-gpu) for the workers, e.g.
  # 123456789012.dkr.ecr.us-west-2.amazonaws.com/tmcl-platform:0.1.0-cpu
  head_image: REPLACE_ME_REGISTRY/tmcl-platform:0.1.0-cpu
  worker_image: REPLACE_ME_REGISTRY/tmcl-platform:0.1.0-gpu
  container_name: tmcl
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - --env MUJOCO_GL=egl
    # the tracking server's CA certificate (public; initialization_commands put it on the host), with which
    # every process of the cluster verifies the server's TLS certificate (MLflow's client and the platform's
    # own checks)
    - --volume /opt/tmcl/tls:/opt/tmcl/tls:ro
    - --env MLFLOW_TRACKING_SERVER_CERT_PATH=/opt/tmcl/tls/ca.pem
    # the head ends itself after this many minutes with no Ray job running and no worker up (0: never);
    # docs/cluster.md, "The head stops itself when idle"
    - --env TMCL_IDLE_STOP_MINUTES=60
  # Ray sizes /dev/shm for its object store from each host's memory, and starts the container with the
  # NVIDIA runtime where the host has it (the AMI below does)

# Every set-up command is stated (none for the container: the images hold everything, pinned), so that
# Ray adds none of its defaults (an unpinned boto3 on the head, a nightly Ray where `ray` is missing).
# On each host, before its container starts: log in to the registry, in the node's own region (from the
# instance metadata, IMDSv2). EDIT: the registry host
initialization_commands:
  - >-
    TOKEN=$(curl -sfX PUT http://169.254.169.254/latest/api/token -H "X-aws-ec2-metadata-token-ttl-seconds: 300")
    && REGION=$(curl -sf -H "X-aws-ec2-metadata-token: $TOKEN" http://169.254.169.254/latest/meta-data/placement/region)
    && aws ecr get-login-password --region "$REGION" |
    docker login --username AWS --password-stdin REPLACE_ME_REGISTRY
  # the tracking server's CA certificate from the bucket (setup.py up put it there), for the containers'
  # mount above. EDIT: the bucket
  - >-
    TOKEN=$(curl -sfX PUT http://169.254.169.254/latest/api/token -H "X-aws-ec2-metadata-token-ttl-seconds: 300")
    && REGION=$(curl -sf -H "X-aws-ec2-metadata-token: $TOKEN" http://169.254.169.254/latest/meta-data/placement/region)
    && sudo install -d -m 755 /opt/tmcl/tls
    && sudo aws s3 cp --quiet --region "$REGION" s3://REPLACE_ME_BUCKET/setup/tls/ca.pem /opt/tmcl/tls/ca.pem
    && sudo chmod 644 /opt/tmcl/tls/ca.pem
setup_commands: []
head_setup_commands: []
worker_setup_commands: []

available_node_types:
  head:
    # the head runs the job's driver and the sweep's orchestration, no trial: CPU 0 keeps trials off it
    # (the tracking server runs on an instance of its own, with a role of its own: docs/cluster.md)
    resources: {"CPU": 0}
    node_config:
      InstanceType: m6i.xlarge
      # EDIT: "Deep Learning Base OSS Nvidia Driver GPU AMI (Ubuntu 22.04)" in your region (Docker and the
      # NVIDIA container toolkit on the host); docs/cluster.md, "The machine image", says how to find its ID
      ImageId: REPLACE_ME_AMI_ID
      # the head launches workers and passes them their role: docs/cluster.md, "Roles for the nodes"
      # EDIT: your account id
      IamInstanceProfile:
        Arn: arn:aws:iam::REPLACE_ME_ACCOUNT_ID:instance-profile/tmcl-head
      # EDIT: the group setup.py up made (SSH from your address only, the nodes to each other, nothing else)
      SecurityGroupIds: [REPLACE_ME_SECURITY_GROUP]
      # IMDSv2 only (a session token for every metadata read); 2 hops: the containers reach it too
      MetadataOptions: {HttpTokens: required, HttpEndpoint: enabled, HttpPutResponseHopLimit: 2}
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 60, VolumeType: gp3}
      # a shutdown from inside (the idle stop below) terminates the head: it holds nothing (the runs are
      # in RDS and the bucket, a sweep's state in the bucket); `ray up` makes a new one
      InstanceInitiatedShutdownBehavior: terminate
      # at the head's first boot, on the host: the idle stop (docker/aws/idle-stop.sh, every minute from
      # cron) EDIT: the bucket (setup.py put idle-stop.sh there)
      UserData: |
        #!/bin/bash
        set -euo pipefail
        exec > /var/log/tmcl-boot.log 2>&1
        install -d -m 700 /opt/tmcl
        aws s3 cp s3://REPLACE_ME_BUCKET/setup/idle-stop.sh /opt/tmcl/idle-stop.sh
        echo '* * * * * root bash /opt/tmcl/idle-stop.sh >> /var/log/tmcl-idle-stop.log 2>&1' > /etc/cron.d/tmcl-idle-stop
  # The GPU workers: none kept up (min_workers 0). A sweep's trials ask the autoscaler for nodes of
  # {"CPU": 4, "GPU": 1}; both types below fit, and the head's autoscaler picks with
  # workers.infra.autoscaler_score.prefer_spot (head_start_ray_commands): a "-spot" type first, the other
  # where a spot launch failed recently (no capacity, the spot quota) or the spot type is at its
  # max_workers. One trial per node: its learner and rollout workers share the GPU
  # (run.learner_gpus / run.worker_gpus).
  gpu-spot:
    # at the spot price (about 40 % of on-demand). AWS may reclaim one at two minutes' notice: its trial
    # is retried from its last checkpoint (tmcl sweep's max_failures), on another node;
    # docs/cluster.md, "Spot nodes and reclaims"
    min_workers: 0
    max_workers: 4
    resources: {"CPU": 4, "GPU": 1}
    node_config:
      InstanceType: g5.xlarge  # 4 vCPUs, 16 GB, 1 NVIDIA A10G (24 GB)
      ImageId: REPLACE_ME_AMI_ID  # EDIT: the same AMI as the head
      # trials write their checkpoints to the bucket (--storage-path s3://...) from here
      IamInstanceProfile:
        Arn: arn:aws:iam::REPLACE_ME_ACCOUNT_ID:instance-profile/tmcl-worker  # EDIT: your account id
      SecurityGroupIds: [REPLACE_ME_SECURITY_GROUP]  # EDIT: the same group as the head
      MetadataOptions: {HttpTokens: required, HttpEndpoint: enabled, HttpPutResponseHopLimit: 2}
      InstanceMarketOptions: {MarketType: spot}
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 100, VolumeType: gp3}  # the GPU image is ~10 GB; Ray's logs and spill
  gpu-ondemand:
    # the same node on demand: the fallback where spot cannot be had
    min_workers: 0
    max_workers: 2
    resources: {"CPU": 4, "GPU": 1}
    node_config:
      InstanceType: g5.xlarge
      ImageId: REPLACE_ME_AMI_ID  # EDIT: the same AMI as the head
      IamInstanceProfile:
        Arn: arn:aws:iam::REPLACE_ME_ACCOUNT_ID:instance-profile/tmcl-worker  # EDIT: your account id
      SecurityGroupIds: [REPLACE_ME_SECURITY_GROUP]  # EDIT: the same group as the head
      MetadataOptions: {HttpTokens: required, HttpEndpoint: enabled, HttpPutResponseHopLimit: 2}
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 100, VolumeType: gp3}

head_node_type: head

head_start_ray_commands:
  - ray stop
  # the autoscaler's choice among node types that fit: spot first, on-demand as the fallback
  - >-
    RAY_AUTOSCALER_UTILIZATION_SCORER=workers.infra.autoscaler_score.prefer_spot
    ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379
