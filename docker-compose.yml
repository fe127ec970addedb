# Pirqa on one host: the API, the workers, and what they need.
#
#   docker compose up -d                       API, projector, CPU inferencer, trainer, beat
#   docker compose --profile gpu up -d --scale inferencer-cpu=0 --scale trainer=0
#                                              ... with the GPU inferencer and trainer instead
#                                              of the CPU ones
#   docker compose --profile gpu --profile multigpu up -d --scale inferencer-cpu=0 \
#       --scale trainer=0 --scale trainer-gpu=0   ... one training run on all the GPUs
#   docker compose exec api pirqa admin create-team NAME
#   docker compose exec api pirqa admin create-key --team NAME --role member
#
# Published ports: the API (8000), MinIO's S3 API (9000, for presigned URLs) and, on loopback
# only, Grafana (3000, over HTTP: reach it through an SSH tunnel or a TLS proxy), Prometheus
# (9090) and Alertmanager (9093). Secrets, the public S3 address and the alert webhook come
# from the environment (or an .env file): compose refuses to start while one is unset.
#
# Every service has CPU and memory limits (deploy.resources.limits, honoured by
# `docker compose up`): one job cannot starve the database or the broker. A worker over its
# memory limit is killed by the kernel and restarted (restart: unless-stopped); the
# reconciler resends its job, which fails with the reason after PIRQA_JOB_MAX_ATTEMPTS.
# The workers' limits are set by PIRQA_*_CPUS / PIRQA_*_MEMORY (defaults below).

name: pirqa

x-pirqa-env: &pirqa-env
  PIRQA_DATABASE_URL: postgresql://pirqa:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (in .env)}@postgres:5432/pirqa
  PIRQA_BROKER_URL: redis://redis:6379/0
  PIRQA_S3_ENDPOINT: minio:9000
  PIRQA_S3_ACCESS_KEY: ${MINIO_ROOT_USER:-pirqa}
  PIRQA_S3_SECRET_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (in .env)}
  PIRQA_S3_BUCKET: pirqa
  PIRQA_S3_SECURE: "false"
  # where clients reach MinIO (presigned downloads and part uploads are signed for it):
  # minio:9000 is reachable inside this network only; e.g. https://files.example.org behind
  # the reverse proxy that also fronts the API, or http://<host>:9000
  PIRQA_S3_PUBLIC_ENDPOINT: ${PIRQA_S3_PUBLIC_ENDPOINT:?set PIRQA_S3_PUBLIC_ENDPOINT, the address clients reach MinIO at}
  # the reverse proxy's address: X-Forwarded-For is believed from it only
  PIRQA_FORWARDED_ALLOW_IPS: ${PIRQA_FORWARDED_ALLOW_IPS:-}
  PIRQA_SECRET_KEY: ${PIRQA_SECRET_KEY:?set PIRQA_SECRET_KEY (in .env)}
  PIRQA_DATA_DIR: /var/lib/pirqa
  PROMETHEUS_MULTIPROC_DIR: /tmp/pirqa-metrics
  # the longest job must finish well within Redis's visibility timeout
  PIRQA_TASK_SOFT_TIME_LIMIT_S: "21600"
  PIRQA_TASK_TIME_LIMIT_S: "22200"
  PIRQA_VISIBILITY_TIMEOUT_S: "43200"

# the trainer's and the beat's knobs (see services/trainer/training.py TrainerSettings)
x-pirqa-train-env: &pirqa-train-env
  PIRQA_TRAIN_MIN_NEW_STRUCTURES: ${PIRQA_TRAIN_MIN_NEW_STRUCTURES:-20}
  PIRQA_TRAIN_SHARED_TEAMS: ${PIRQA_TRAIN_SHARED_TEAMS:-}
  PIRQA_TRAIN_STEPS: ${PIRQA_TRAIN_STEPS:-2000}
  PIRQA_TRAIN_BATCH_SIZE: ${PIRQA_TRAIN_BATCH_SIZE:-4}
  PIRQA_TRAIN_CROP_WIDTH: ${PIRQA_TRAIN_CROP_WIDTH:-256}
  PIRQA_TRAIN_GENERATOR: ${PIRQA_TRAIN_GENERATOR:-tiny}
  PIRQA_TRAIN_METHOD: ${PIRQA_TRAIN_METHOD:-ours}
  # the team whose operators manage the institution's shared model
  PIRQA_INSTITUTION_TEAM: ${PIRQA_INSTITUTION_TEAM:-}

x-app: &app
  build: &app-build
    context: .
    dockerfile: Dockerfile
    target: worker
  image: pirqa/worker:0.1.0
  environment: *pirqa-env
  user: "10001:10001"
  restart: unless-stopped
  read_only: true
  tmpfs:
    - /tmp
  volumes:
    - pirqa-work:/var/lib/pirqa

x-after-migrations: &after-migrations
  postgres:
    condition: service_healthy
  redis:
    condition: service_healthy
  minio-init:
    condition: service_completed_successfully
  migrate:
    condition: service_completed_successfully

# limits of the small services (the big ones set theirs)
x-small: &small-limits
  resources:
    limits: {cpus: "1", memory: 1g}

x-worker-health: &worker-health
  test: ["CMD", "python", "-c",
         "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9101/metrics', timeout=3)"]
  interval: 15s
  timeout: 5s
  retries: 5
  start_period: 30s

services:
  postgres:
    image: postgres:16.4-bookworm
    environment:
      POSTGRES_USER: pirqa
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD (in .env)}
      POSTGRES_DB: pirqa
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U pirqa -d pirqa"]
      interval: 5s
      timeout: 3s
      retries: 20
    deploy:
      resources:
        limits: {cpus: "2", memory: 2g}
    restart: unless-stopped

  redis:
    image: redis:7.4.1-bookworm
    # the broker only carries job ids; Postgres holds job state and the reconciler resends
    # what a restart loses, but keeping the queue on disk saves that wait
    # below its memory limit (the kernel would kill it at the limit), and never evicting: an
    # evicted message is a job the reconciler must find and resend; a full Redis refuses
    # writes instead (the job rows stay in PostgreSQL and the reconciler sends them later)
    command: ["redis-server", "--appendonly", "yes", "--save", "", "--maxmemory", "768mb",
              "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    deploy: *small-limits
    restart: unless-stopped

  minio:
    image: minio/minio:RELEASE.2024-10-13T13-34-11Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-pirqa}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (in .env)}
    volumes:
      - minio-data:/data
    ports:
      - "9000:9000"  # the S3 API only (buckets private: presigned URLs open one object)
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20
    deploy:
      resources:
        limits: {cpus: "2", memory: 2g}
    restart: unless-stopped

  minio-init:
    image: minio/mc:RELEASE.2024-10-08T09-37-26Z
    depends_on:
      minio:
        condition: service_healthy
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-pirqa}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (in .env)}
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        mc alias set pirqa http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" &&
        mc mb --ignore-existing pirqa/pirqa &&
        mc anonymous set none pirqa/pirqa
    deploy:
      resources:
        limits: {cpus: "0.5", memory: 256m}
    restart: "no"

  migrate:
    <<: *app
    command: ["pirqa", "admin", "migrate"]
    depends_on:
      postgres:
        condition: service_healthy
    deploy:
      resources:
        limits: {cpus: "1", memory: 512m}
    restart: "no"

  api:
    <<: *app
    build:
      <<: *app-build
      target: api
    image: pirqa/api:0.1.0
    # one API process per core the container gets
    command: ["pirqa", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "no",
              "--api-workers", "2"]
    ports:
      - "8000:8000"
    depends_on: *after-migrations
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 20s
    deploy:
      resources:
        limits:  # two API processes
          cpus: ${PIRQA_API_CPUS:-2}
          memory: ${PIRQA_API_MEMORY:-2g}

  projector:
    <<: *app
    command: ["pirqa", "worker", "--queues", "projection", "--concurrency", "2",
              "--metrics-port", "9101"]
    depends_on: *after-migrations
    healthcheck: *worker-health
    deploy:
      resources:
        # two jobs at once; a job reads at most PIRQA_MAX_JOB_POINTS (40 M) points, and a
        # decoded point cost a projection worker about 92 bytes (20 M points took one from
        # 345 MB to 2.19 GB): 2 x 3.7 GB for the points, and the worker itself
        limits:
          cpus: ${PIRQA_PROJECTOR_CPUS:-2}
          memory: ${PIRQA_PROJECTOR_MEMORY:-9g}

  inferencer:
    <<: *app
    profiles: ["gpu"]
    build:
      <<: *app-build
      target: gpu
    image: pirqa/gpu:0.1.0
    # one task per GPU: start one inferencer per GPU, each with its CUDA_VISIBLE_DEVICES
    command: ["pirqa", "worker", "--queues", "inference", "--concurrency", "1",
              "--metrics-port", "9101"]
    environment:
      <<: *pirqa-env
      CUDA_VISIBLE_DEVICES: "0"
    deploy:
      resources:
        limits:
          cpus: ${PIRQA_INFERENCER_CPUS:-4}
          memory: ${PIRQA_INFERENCER_MEMORY:-8g}
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    depends_on: *after-migrations
    healthcheck: *worker-health

  inferencer-cpu:
    <<: *app
    build:
      <<: *app-build
      target: ml-cpu
    image: pirqa/ml-cpu:0.1.0
    command: ["pirqa", "worker", "--queues", "inference", "--concurrency", "1",
              "--metrics-port", "9101"]
    depends_on: *after-migrations
    healthcheck: *worker-health
    deploy:
      resources:
        # the base network on a 384 x 9353 image peaked at 1.1 GB (BENCHMARKS.md), the
        # mesh and the clouds of one structure come on top
        limits:
          cpus: ${PIRQA_INFERENCER_CPUS:-4}
          memory: ${PIRQA_INFERENCER_MEMORY:-8g}

  trainer:
    <<: *app
    build:
      <<: *app-build
      target: ml-cpu
    image: pirqa/ml-cpu:0.1.0
    command: ["pirqa", "worker", "--queues", "training", "--concurrency", "1",
              "--metrics-port", "9101"]
    environment:
      <<: [*pirqa-env, *pirqa-train-env]
      PIRQA_TRAIN_DEVICE: cpu
    depends_on: *after-migrations
    healthcheck: *worker-health
    deploy:
      resources:
        limits:
          cpus: ${PIRQA_TRAINER_CPUS:-4}
          memory: ${PIRQA_TRAINER_MEMORY:-8g}

  # the GPU trainer: `docker compose --profile gpu up -d --scale trainer=0`. One service per
  # GPU: copy this one as trainer-gpu-1 with CUDA_VISIBLE_DEVICES "1", and so on; each
  # trains one job at a time on the one GPU it sees (cuda:0 inside the container)
  trainer-gpu:
    <<: *app
    profiles: ["gpu"]
    build:
      <<: *app-build
      target: gpu
    image: pirqa/gpu:0.1.0
    command: ["pirqa", "worker", "--queues", "training", "--concurrency", "1",
              "--metrics-port", "9101"]
    environment:
      <<: [*pirqa-env, *pirqa-train-env]
      CUDA_VISIBLE_DEVICES: "0"
      PIRQA_TRAIN_DEVICE: cuda
    deploy:
      resources:
        limits:
          cpus: ${PIRQA_TRAINER_CPUS:-4}
          memory: ${PIRQA_TRAINER_MEMORY:-8g}
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    depends_on: *after-migrations
    healthcheck: *worker-health

  # one training run on all of this host's GPUs: `docker compose --profile multigpu up -d
  # --scale trainer=0`. The job runs `torchrun --nproc_per_node $PIRQA_TRAIN_GPUS -m
  # pirqa.train_dist`: one DDP rank per GPU (NCCL, cuda:LOCAL_RANK), rank 0 writes the
  # checkpoints; batch_size is per rank. A job fails with a clear message if the container
  # sees fewer GPUs than PIRQA_TRAIN_GPUS.
  trainer-multigpu:
    <<: *app
    profiles: ["multigpu"]
    build:
      <<: *app-build
      target: gpu
    image: pirqa/gpu:0.1.0
    command: ["pirqa", "worker", "--queues", "training", "--concurrency", "1",
              "--metrics-port", "9101"]
    environment:
      <<: [*pirqa-env, *pirqa-train-env]
      PIRQA_TRAIN_DEVICE: cuda
      PIRQA_TRAIN_PROCESSES: ${PIRQA_TRAIN_GPUS:-2}
    shm_size: "8gb"  # NCCL between the ranks goes through shared memory
    deploy:
      resources:
        limits:  # a rank per GPU: each with its own data loading and model copy
          cpus: ${PIRQA_TRAINER_MULTIGPU_CPUS:-8}
          memory: ${PIRQA_TRAINER_MULTIGPU_MEMORY:-32g}
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]
    depends_on: *after-migrations
    healthcheck: *worker-health

  beat:
    <<: *app
    # the reconciler: resends jobs whose message was lost, fails jobs past their attempts;
    # the scheduled retraining (PIRQA_TRAIN_MIN_NEW_STRUCTURES and the job params)
    command: ["pirqa", "beat", "--metrics-port", "9101"]
    environment:
      <<: [*pirqa-env, *pirqa-train-env]
    depends_on: *after-migrations
    healthcheck: *worker-health
    deploy: *small-limits

  prometheus:
    image: prom/prometheus:v2.55.1
    command: ["--config.file=/etc/prometheus/prometheus.yml",
              "--storage.tsdb.path=/prometheus", "--storage.tsdb.retention.time=30d"]
    user: "65534:65534"
    volumes:
      - ./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./deploy/alerts.yml:/etc/prometheus/alerts.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      api:
        condition: service_healthy
      alertmanager:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/healthy"]
      interval: 10s
      timeout: 5s
      retries: 5
    deploy:
      resources:
        limits: {cpus: "1", memory: 2g}
    restart: unless-stopped

  # routes the alerts of deploy/alerts.yml (deploy/alertmanager.yml): grouped, repeated, to
  # the webhook PIRQA_ALERT_WEBHOOK_URL (a chat or paging service's incoming webhook, or any
  # HTTP receiver of Alertmanager's JSON); silences at http://127.0.0.1:9093
  alertmanager:
    image: prom/alertmanager:v0.27.0
    user: "65534:65534"
    # the webhook URL (it carries the receiver's token) goes to a file on the tmpfs, which
    # the configuration reads (url_file): it is never written into a config on disk
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        umask 077 && printf '%s' "$$PIRQA_ALERT_WEBHOOK_URL" > /tmp/webhook-url &&
        exec /bin/alertmanager --config.file=/etc/alertmanager/alertmanager.yml
        --storage.path=/alertmanager --web.listen-address=:9093
    environment:
      PIRQA_ALERT_WEBHOOK_URL: ${PIRQA_ALERT_WEBHOOK_URL:?set PIRQA_ALERT_WEBHOOK_URL, where Alertmanager sends the alerts}
    read_only: true
    tmpfs:
      - /tmp
    volumes:
      - ./deploy/alertmanager.yml:/etc/alertmanager/alertmanager.yml:ro
      - alertmanager-data:/alertmanager
    ports:
      - "127.0.0.1:9093:9093"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9093/-/healthy"]
      interval: 10s
      timeout: 5s
      retries: 5
    deploy: *small-limits
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.3.0
    user: "472:0"
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD (in .env)}
      GF_USERS_ALLOW_SIGN_UP: "false"
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      prometheus:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 10s
      timeout: 5s
      retries: 5
    deploy: *small-limits
    restart: unless-stopped

volumes:
  postgres-data:
  redis-data:
  minio-data:
  pirqa-work:
  prometheus-data:
  alertmanager-data:
  grafana-data:
