# BulletTime on one host: Redis (AOF on, never evicts), the API, one CPU worker for prepare and N GPU
# workers for training and rendering, all sharing one storage volume.
#   docker compose -f docker/compose.yaml up -d --scale worker-gpu=2
#   docker compose -f docker/compose.yaml exec api bullettime keys create my-studio
x-env: &env
  REDIS_URL: redis://redis:6379/0
  BULLETTIME_STORAGE: /data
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

  api:
    build: {context: .., dockerfile: docker/Dockerfile.api}
    environment: *env
    volumes: ["storage:/data"]
    ports: ["8000:8000"]
    depends_on: {redis: {condition: service_healthy}}
    restart: unless-stopped

  worker-cpu:
    build: {context: .., dockerfile: docker/Dockerfile.worker}
    command: ["bullettime", "worker", "--queues", "cpu"]
    environment: *env
    volumes: ["storage:/data"]
    depends_on: {redis: {condition: service_healthy}}
    stop_grace_period: 60s  # a warm shutdown lets the running stage finish or checkpoint
    restart: unless-stopped

  worker-gpu:
    build: {context: .., dockerfile: docker/Dockerfile.worker}
    command: ["bullettime", "worker", "--queues", "gpu"]
    environment: *env
    volumes: ["storage:/data"]
    depends_on: {redis: {condition: service_healthy}}
    stop_grace_period: 60s
    restart: unless-stopped
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

volumes:
  redis-data:
  storage:
