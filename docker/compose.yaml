# BulletTime: Redis (AOF on, never evicts), an S3 object store (SeaweedFS), the API, one CPU worker for prepare
# and N GPU workers for training and rendering. They share nothing but the network: every artifact lives in
# the bucket, each service keeps only its own scratch folder, so any service can move to another host
# (docker/README.md says how).
#   docker compose -f docker/compose.yaml up -d --scale worker-gpu=2
#   docker compose -f docker/compose.yaml exec api bullettime keys create my-studio
# docker/check.sh builds the images and runs this file (with compose.offline.yaml) end to end.
x-env: &env
  REDIS_URL: redis://redis:6379/0
  BULLETTIME_STORAGE: s3://bullettime/data
  BULLETTIME_SCRATCH: /scratch
  AWS_ENDPOINT_URL: http://s3:8333
  AWS_ACCESS_KEY_ID: bullettime       # SeaweedFS takes any key pair until identities are configured; a real
  AWS_SECRET_ACCESS_KEY: bullettime   # bucket's credentials go here (or in the hosts' AWS profiles)
  AWS_DEFAULT_REGION: us-east-1
  # training defaults for scenes that do not say; every service reads the same (stage time limits use them)
  BULLETTIME_TRAIN_PRESET: rfct-paper
  BULLETTIME_TRAIN_MINUTES: "30"

services:
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec", "--maxmemory-policy", "noeviction"]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
    restart: unless-stopped

  s3:
    image: chrislusf/seaweedfs:4.48
    command: ["server", "-dir=/data", "-s3", "-s3.port=8333"]
    volumes: ["s3-data:/data"]
    restart: unless-stopped

  bucket:  # one shot: the bucket BULLETTIME_STORAGE names, made once the store answers (kept if it exists)
    image: bullettime-api
    environment: *env
    command: ["python", "-m", "worker.make_bucket"]
    healthcheck: {disable: true}
    depends_on: [s3]

  api:
    image: bullettime-api
    build: {context: .., dockerfile: docker/Dockerfile.api}
    environment:
      <<: *env
      BULLETTIME_HTTP_PROCESSES: "2"  # API processes on the port: one event loop is one core (docs/speed.md)
    tmpfs: ["/scratch:size=8g"]  # uploads are received and probed here, then put in the bucket
    ports: ["8000:8000"]
    depends_on: {redis: {condition: service_healthy}, bucket: {condition: service_completed_successfully}}
    restart: unless-stopped

  worker-cpu:
    image: bullettime-worker
    build: {context: .., dockerfile: docker/Dockerfile.worker}
    command: ["bullettime", "worker", "--queues", "cpu"]
    environment: *env
    volumes: ["/scratch"]  # a stage's working copy, pulled from the bucket and cleaned after it
    depends_on: {redis: {condition: service_healthy}, bucket: {condition: service_completed_successfully}}
    stop_grace_period: 60s  # a warm shutdown lets the running stage finish or checkpoint
    restart: unless-stopped

  worker-gpu:
    image: bullettime-worker
    build: {context: .., dockerfile: docker/Dockerfile.worker}
    command: ["bullettime", "worker", "--queues", "gpu"]
    environment: *env
    volumes: ["/scratch"]
    depends_on: {redis: {condition: service_healthy}, bucket: {condition: service_completed_successfully}}
    stop_grace_period: 60s
    restart: unless-stopped
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

volumes:
  redis-data:
  s3-data:
