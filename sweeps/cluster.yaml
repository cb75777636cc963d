# Ray cluster launcher template for DiDrive on AWS (docs/cluster.md walks through it).
#
#   python -m build --wheel                 # dist/didrive-0.1.0-py3-none-any.whl (shipped below)
#   ray up sweeps/cluster.yaml              # head + workers; ships ~/.ray/auth_token to them
#   ray submit sweeps/cluster.yaml sweeps/submit.py -- sweep sweeps/ablation.yaml
#   ray dashboard sweeps/cluster.yaml       # port-forwards the dashboard to localhost:8265
#   ray down sweeps/cluster.yaml
#
# Replace every REPLACE_ME (the EFS file system that is the shared storage) before `ray up`.
# tests/test_cluster.py validates this file with Ray's own cluster config validation.
#
# Security: the Ray dashboard (which also serves the Jobs API) and the MLflow server bind to
# 127.0.0.1 on the head; reach them through SSH tunnels (`ray dashboard`, `ray attach -p`), never
# by opening ports in the security group. Ray 2.61 also asks for its auth token (auth_mode).

cluster_name: didrive

# Worker nodes on top of the head; the autoscaler adds them for pending trials.
max_workers: 4
upscaling_speed: 1.0
idle_timeout_minutes: 10

# Token authentication between nodes and for the dashboard / Jobs API (Ray's default).
auth_mode: token

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a
  cache_stopped_nodes: false
  # Nodes talk over private addresses; the head keeps its public one for SSH only.
  use_internal_ips: false

# Your own EC2 key pair (KeyName below): the launcher SSHes in with it, and the workers use it to
# tunnel to the head's loopback-only MLflow server (worker_setup_commands).
auth:
  ssh_user: ubuntu
  ssh_private_key: ~/.ssh/didrive-cluster.pem

# Ray's CPU image: Python 3.11 and ray[default]==2.61.0 already there, the same on every node.
docker:
  image: rayproject/ray:2.61.0-py311-cpu
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    # The shared storage, mounted on the host by initialization_commands, seen by the container.
    - -v /mnt/didrive:/mnt/didrive

available_node_types:
  head:
    # CPU 0: the head runs the sweep driver, the Jobs API and MLflow, never trials or actors.
    resources: {"CPU": 0}
    node_config:
      InstanceType: m6i.xlarge
      KeyName: didrive-cluster
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 100}
  cpu_worker:
    min_workers: 1
    max_workers: 4
    # 16 vCPUs = 16 one-CPU trials (or collector/evaluator actors), or 16/T training runs of
    # T torch threads each (`didrive pipeline --threads`, a sweep's `train.threads`: a run asks
    # Ray for as many CPUs as it has threads, all on one node); `worker_node` is a custom
    # resource a job can ask for to pin work to these machines.
    resources: {"CPU": 16, "worker_node": 1}
    node_config:
      InstanceType: c6i.4xlarge
      KeyName: didrive-cluster
      InstanceMarketOptions:
        MarketType: spot
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 100}

  gpu_worker:
    min_workers: 0
    max_workers: 2
    # One NVIDIA A10G (24 GB) and 8 vCPUs: training with `--device cuda` (a pipeline training
    # job asks Ray for a whole GPU, a sweep trial for `gpus_per_trial`, evaluator actors share
    # one). Ray's GPU image, and torch's CUDA build from PyPI (its default Linux wheel) in
    # place of the CPU wheel that setup_commands installs on every node. docs/cluster.md,
    # "Training on GPUs".
    resources: {"CPU": 8, "GPU": 1, "worker_node": 1}
    node_config:
      InstanceType: g5.2xlarge
      KeyName: didrive-cluster
      InstanceMarketOptions:
        MarketType: spot
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 150}
    docker:
      worker_image: rayproject/ray:2.61.0-py311-gpu
    # This type's own list replaces the global worker_setup_commands: the CUDA torch, then the
    # same MLflow tunnel as every worker (see worker_setup_commands below).
    worker_setup_commands:
      - pip uninstall -q -y torch && pip install -q torch==2.13.0
      - python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'"
      - chmod 600 ~/.ssh/didrive-cluster.pem
      - >-
        pgrep -f "127.0.0.1:5000:127.0.0.1:5000" >/dev/null ||
        ssh -i ~/.ssh/didrive-cluster.pem -o StrictHostKeyChecking=accept-new
        -o ServerAliveInterval=30 -o ExitOnForwardFailure=yes
        -f -N -L 127.0.0.1:5000:127.0.0.1:5000 ubuntu@$RAY_HEAD_IP

head_node_type: head

# REMOTE: LOCAL, copied to every node before setup_commands. The wheel carries the code and the
# packaged sweep files; build it first with `python -m build --wheel`.
file_mounts:
  "~/didrive-dist": "./dist"
  "~/.ssh/didrive-cluster.pem": "~/.ssh/didrive-cluster.pem"

rsync_exclude:
  - "**/__pycache__"

# Run on the host, before Docker: mount the shared storage (an EFS file system reachable from the
# cluster's security group) at /mnt/didrive on every node.
initialization_commands:
  - sudo apt-get -qq update && sudo apt-get -qq install -y nfs-common
  - sudo mkdir -p /mnt/didrive
  - >-
    mountpoint -q /mnt/didrive ||
    sudo mount -t nfs4 -o nfsvers=4.1,rsize=1048576,wsize=1048576,hard,timeo=600,retrans=2
    REPLACE_ME_fs-id.efs.us-west-2.amazonaws.com:/ /mnt/didrive
  - sudo chmod 1777 /mnt/didrive

# Every node (inside the container): the CPU torch wheel first, pinned as scripts/setup does
# (a bare `torch` would pull a multi-GB CUDA build), then the package with its dependencies.
setup_commands:
  - pip install -q --index-url https://download.pytorch.org/whl/cpu torch==2.13.0
  - pip install -q ~/didrive-dist/didrive-*.whl
  # For every process started on the node (Ray, and so every job, trial and actor): the shared
  # storage (Tune's storage_path: sweeps/submit.py's default --out), the MLflow server, one
  # BLAS thread per worker process.
  - >-
    grep -q DIDRIVE_STORAGE ~/.bashrc ||
    printf '%s\n'
    'export DIDRIVE_STORAGE=/mnt/didrive/runs'
    'export MLFLOW_TRACKING_URI=http://127.0.0.1:5000'
    'export OMP_NUM_THREADS=1 RAY_USAGE_STATS_ENABLED=0'
    >> ~/.bashrc

# The head only: the MLflow tracking server, bound to 127.0.0.1, its store and artifacts on the
# shared storage so that the runs outlive the cluster.
head_setup_commands:
  - mkdir -p /mnt/didrive/mlflow/artifacts /mnt/didrive/runs
  - >-
    pgrep -f "mlflow server" >/dev/null ||
    nohup mlflow server --host 127.0.0.1 --port 5000
    --backend-store-uri sqlite:////mnt/didrive/mlflow/mlflow.db
    --artifacts-destination /mnt/didrive/mlflow/artifacts
    > /tmp/mlflow-server.log 2>&1 &

# Workers: sweep trials log their own training runs, so every worker needs the server too. An SSH
# tunnel makes the worker's 127.0.0.1:5000 the head's 127.0.0.1:5000 (the server stays off the
# network). The launcher sets RAY_HEAD_IP for worker setup commands.
worker_setup_commands:
  - chmod 600 ~/.ssh/didrive-cluster.pem
  - >-
    pgrep -f "127.0.0.1:5000:127.0.0.1:5000" >/dev/null ||
    ssh -i ~/.ssh/didrive-cluster.pem -o StrictHostKeyChecking=accept-new
    -o ServerAliveInterval=30 -o ExitOnForwardFailure=yes
    -f -N -L 127.0.0.1:5000:127.0.0.1:5000 ubuntu@$RAY_HEAD_IP

head_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; ray start --head --port=6379 --object-manager-port=8076
    --autoscaling-config=~/ray_bootstrap_config.yaml
    --dashboard-host=127.0.0.1 --dashboard-port=8265 --disable-usage-stats

worker_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
    --disable-usage-stats
