# compose.yaml on a host that reaches no image registry (what docker/check.sh runs):
#   docker-compose -f docker/compose.yaml -f docker/compose.offline.yaml up -d --scale worker-gpu=0
# The public redis and seaweedfs images replaced by docker/Dockerfile.stores (same commands), and with no GPU
# the CPU worker serving both queues.
services:
  redis:
    image: bullettime-stores
  s3:
    image: bullettime-stores
  worker-cpu:
    command: ["bullettime", "worker", "--queues", "cpu,gpu"]
