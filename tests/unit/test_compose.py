"""The deployment files, checked without Docker (no `docker compose` on the development
machines): docker-compose.yml, the Dockerfile, deploy/prometheus.yml, deploy/alerts.yml,
deploy/alertmanager.yml and the Grafana dashboard."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import yaml

from pirqa import metrics

ROOT = Path(__file__).resolve().parents[2]
INFRA = {"postgres", "redis", "minio", "minio-init", "prometheus", "alertmanager", "grafana"}
APP = {"migrate", "api", "projector", "inferencer", "inferencer-cpu", "trainer", "trainer-gpu",
       "trainer-multigpu",
       "beat"}
WORKERS = {"projector", "inferencer", "inferencer-cpu", "trainer", "trainer-gpu",
           "trainer-multigpu", "beat"}
ONE_SHOT = {"minio-init", "migrate"}


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


@pytest.fixture(scope="module")
def services(compose: dict) -> dict:
    return compose["services"]


def test_every_required_service_is_there(services: dict) -> None:
    assert set(services) == INFRA | APP


def test_images_are_pinned_and_apps_are_built(services: dict) -> None:
    targets = set(re.findall(r"^FROM \S+ AS (\S+)$", (ROOT / "Dockerfile").read_text(), re.M))
    for name, svc in services.items():
        image = svc.get("image", "")
        if name in APP:
            assert svc["build"]["dockerfile"] == "Dockerfile"
            assert svc["build"]["target"] in targets, name
        else:
            assert "build" not in svc
        tag = image.rsplit(":", 1)[-1] if ":" in image else ""
        assert tag and tag != "latest", f"{name} image {image!r} is not pinned"


def test_long_running_services_have_healthchecks(services: dict) -> None:
    for name, svc in services.items():
        if name in ONE_SHOT:
            assert svc.get("restart") == "no"
            continue
        check = svc.get("healthcheck")
        assert check and check["test"][0] in ("CMD", "CMD-SHELL"), name
        assert check.get("interval") and check.get("retries"), name


def test_dependencies_wait_for_health_or_completion(services: dict) -> None:
    for name, svc in services.items():
        deps = svc.get("depends_on", {})
        assert isinstance(deps, dict), f"{name}: depends_on needs conditions"
        for dep, cond in deps.items():
            assert dep in services, (name, dep)
            want = ("service_completed_successfully" if dep in ONE_SHOT
                    else "service_healthy")
            assert cond["condition"] == want, (name, dep)
    for name in APP - {"migrate"}:
        deps = services[name]["depends_on"]
        assert {"postgres", "redis", "minio-init", "migrate"} <= set(deps), name
    assert services["minio-init"]["depends_on"]["minio"]["condition"] == "service_healthy"


def test_gpu_inferencer_reserves_a_gpu_under_its_profile(services: dict) -> None:
    gpu = services["inferencer"]
    assert gpu["profiles"] == ["gpu"]
    devices = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert devices == [{"driver": "nvidia", "count": 1, "capabilities": ["gpu"]}]
    assert "--concurrency" in gpu["command"]
    assert gpu["command"][gpu["command"].index("--concurrency") + 1] == "1"
    cpu = services["inferencer-cpu"]
    assert "profiles" not in cpu and "reservations" not in cpu["deploy"]["resources"]
    assert cpu["command"][cpu["command"].index("--queues") + 1] == "inference"


def test_gpu_trainer_reserves_a_gpu_and_trainer_settings_reach_trainer_and_beat(
        services: dict) -> None:
    from pirqa.config import Settings

    gpu = services["trainer-gpu"]
    assert gpu["profiles"] == ["gpu"] and gpu["build"]["target"] == "gpu"
    devices = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert devices == [{"driver": "nvidia", "count": 1, "capabilities": ["gpu"]}]
    assert gpu["environment"]["CUDA_VISIBLE_DEVICES"] == "0"
    assert gpu["command"][gpu["command"].index("--concurrency") + 1] == "1"
    cpu = services["trainer"]
    assert "profiles" not in cpu and "reservations" not in cpu["deploy"]["resources"]
    # every PIRQA_TRAIN_* setting, with its compose default, parses as the trainer reads it
    train_vars = {"PIRQA_TRAIN_MIN_NEW_STRUCTURES", "PIRQA_TRAIN_SHARED_TEAMS",
                  "PIRQA_TRAIN_STEPS", "PIRQA_TRAIN_BATCH_SIZE", "PIRQA_TRAIN_CROP_WIDTH",
                  "PIRQA_TRAIN_GENERATOR", "PIRQA_TRAIN_METHOD"}
    for name in ("trainer", "trainer-gpu", "trainer-multigpu", "beat"):
        env = services[name]["environment"]
        assert train_vars <= set(env), name
        assert "@postgres:5432/" in env["PIRQA_DATABASE_URL"], name  # the common env too
        defaults = {k: re.sub(r"^\$\{[A-Z_]+:-(.*)\}$", r"\1", str(v)) for k, v in env.items()
                    if k.startswith("PIRQA_TRAIN_")}
        settings = Settings.from_env(defaults)
        assert (settings.train_min_new_structures, settings.train_steps) == (20, 2000), name
    assert Settings.from_env({"PIRQA_TRAIN_DEVICE": "cuda"}).train_device == "cuda"
    assert services["trainer"]["environment"]["PIRQA_TRAIN_DEVICE"] == "cpu"


def test_multigpu_trainer_runs_one_rank_per_gpu_of_the_host(services: dict) -> None:
    from pirqa.config import Settings

    multi = services["trainer-multigpu"]
    assert multi["profiles"] == ["multigpu"] and multi["build"]["target"] == "gpu"
    devices = multi["deploy"]["resources"]["reservations"]["devices"]
    assert devices == [{"driver": "nvidia", "count": "all", "capabilities": ["gpu"]}]
    env = multi["environment"]
    assert "CUDA_VISIBLE_DEVICES" not in env and multi.get("shm_size")
    processes = re.sub(r"^\$\{PIRQA_TRAIN_GPUS:-(\d+)\}$", r"\1", env["PIRQA_TRAIN_PROCESSES"])
    settings = Settings.from_env({"PIRQA_TRAIN_PROCESSES": processes,
                                  "PIRQA_TRAIN_DEVICE": env["PIRQA_TRAIN_DEVICE"]})
    assert settings.train_processes == 2 and settings.train_device == "cuda"
    assert multi["command"][multi["command"].index("--concurrency") + 1] == "1"


def test_workers_consume_their_queues(services: dict) -> None:
    queues = {name: svc["command"][svc["command"].index("--queues") + 1]
              for name, svc in services.items() if "--queues" in svc.get("command", [])}
    assert queues == {"projector": "projection", "inferencer": "inference",
                      "inferencer-cpu": "inference", "trainer": "training",
                      "trainer-gpu": "training", "trainer-multigpu": "training"}
    assert services["beat"]["command"][:2] == ["pirqa", "beat"]
    assert services["migrate"]["command"] == ["pirqa", "admin", "migrate"]


def test_app_services_run_as_non_root(services: dict) -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    # every final target switches to the unprivileged user
    stages = re.split(r"^FROM ", dockerfile, flags=re.M)[1:]
    for stage in stages:
        name = stage.split()[2] if " AS " in stage.splitlines()[0] else ""
        if name in ("api", "worker", "ml-cpu", "gpu"):
            assert re.search(r"^USER pirqa$", stage, re.M), name
    for name in APP:
        assert services[name]["user"] == "10001:10001", name
    for name in ("prometheus", "alertmanager", "grafana"):
        assert not str(services[name]["user"]).startswith("0")


def test_only_the_needed_ports_are_published(services: dict) -> None:
    published = {name: svc["ports"] for name, svc in services.items() if "ports" in svc}
    assert published == {"api": ["8000:8000"], "grafana": ["127.0.0.1:3000:3000"],
                         "minio": ["9000:9000"], "prometheus": ["127.0.0.1:9090:9090"],
                         "alertmanager": ["127.0.0.1:9093:9093"]}


def test_environment_points_at_the_compose_services(services: dict) -> None:
    env = services["api"]["environment"]
    assert env["PIRQA_BROKER_URL"].startswith("redis://redis:6379")
    assert "@postgres:5432/" in env["PIRQA_DATABASE_URL"]
    assert env["PIRQA_S3_ENDPOINT"] == "minio:9000"
    # Redis must not redeliver a running job: visibility timeout beyond the hard time limit
    assert int(env["PIRQA_VISIBILITY_TIMEOUT_S"]) > int(env["PIRQA_TASK_TIME_LIMIT_S"]) \
        >= int(env["PIRQA_TASK_SOFT_TIME_LIMIT_S"])
    assert "PROMETHEUS_MULTIPROC_DIR" in env
    for name in APP:
        assert services[name]["environment"]["PIRQA_BROKER_URL"] == env["PIRQA_BROKER_URL"]


def test_prometheus_scrapes_the_api_and_every_worker(services: dict) -> None:
    config = yaml.safe_load((ROOT / "deploy" / "prometheus.yml").read_text())
    targets = {t for job in config["scrape_configs"] for sc in job["static_configs"]
               for t in sc["targets"]}
    hosts = {t.split(":")[0] for t in targets} - {"127.0.0.1"}
    assert hosts == {"api", "alertmanager"} | WORKERS
    for name in WORKERS:
        cmd = services[name]["command"]
        port = cmd[cmd.index("--metrics-port") + 1]
        assert f"{name}:{port}" in targets
        assert port in str(services[name]["healthcheck"]["test"])
    assert "api:8000" in targets


def test_grafana_is_provisioned_with_the_datasource_and_dashboard(services: dict) -> None:
    prov = ROOT / "deploy" / "grafana" / "provisioning"
    ds = yaml.safe_load((prov / "datasources" / "prometheus.yml").read_text())
    source = ds["datasources"][0]
    assert source["type"] == "prometheus" and source["url"] == "http://prometheus:9090"
    boards = yaml.safe_load((prov / "dashboards" / "pirqa.yml").read_text())
    mounts = services["grafana"]["volumes"]
    path = boards["providers"][0]["options"]["path"]
    assert any(m.endswith(f":{path}:ro") and "deploy/grafana/dashboards" in m for m in mounts)
    dashboard = json.loads((ROOT / "deploy" / "grafana" / "dashboards"
                            / "pirqa-overview.json").read_text())
    for panel in dashboard["panels"]:
        assert panel["datasource"]["uid"] == source["uid"]


def test_dashboard_uses_only_metrics_pirqa_defines() -> None:
    dashboard = json.loads((ROOT / "deploy" / "grafana" / "dashboards"
                            / "pirqa-overview.json").read_text())
    used = metrics.dashboard_metric_names(dashboard)
    assert used, "the dashboard queries no Pirqa metric"
    assert used <= metrics.metric_names(), used - metrics.metric_names()
    # and it shows each family the issue asks for
    for needed in ("pirqa_http_requests_total", "pirqa_http_request_duration_seconds_bucket",
                   "pirqa_jobs_submitted_total", "pirqa_jobs_finished_total",
                   "pirqa_job_duration_seconds_bucket", "pirqa_job_stage_duration_seconds_bucket",
                   "pirqa_jobs_in_progress", "pirqa_queue_depth", "pirqa_points_processed_total",
                   "pirqa_bytes_moved_total", "pirqa_job_last_success_timestamp_seconds"):
        assert needed in used, needed
    for panel in dashboard["panels"]:
        for target in panel["targets"]:
            assert "job_id" not in target["expr"] and "team" not in target["expr"]


# ------------------------------------------------------------- issue 15 (finding 12)


def test_secrets_and_the_public_s3_endpoint_must_be_set() -> None:
    """``${VAR:?}``: compose refuses to start while a secret is unset (it defaulted to
    ``change-me``); presigned URLs need the address clients reach MinIO at."""
    text = (ROOT / "docker-compose.yml").read_text()
    assert "change-me" not in text
    for var in ("POSTGRES_PASSWORD", "MINIO_ROOT_PASSWORD", "PIRQA_SECRET_KEY",
                "GRAFANA_ADMIN_PASSWORD", "PIRQA_S3_PUBLIC_ENDPOINT", "PIRQA_ALERT_WEBHOOK_URL"):
        assert re.search(r"\$\{" + var + r":\?[^}]+\}", text), var
        assert not re.search(r"\$\{" + var + r":-", text), var
    env = yaml.safe_load(text)["services"]["api"]["environment"]
    assert "PIRQA_S3_PUBLIC_ENDPOINT" in env and "PIRQA_FORWARDED_ALLOW_IPS" in env
    from pirqa.config import Settings

    assert {"s3_public_endpoint", "forwarded_allow_ips"} <= set(Settings.__dataclass_fields__)


def test_grafana_listens_on_loopback_and_minio_serves_presigned_urls(services: dict) -> None:
    assert services["grafana"]["ports"] == ["127.0.0.1:3000:3000"]
    assert services["minio"]["ports"] == ["9000:9000"]  # S3 API only, not the console


def test_prometheus_loads_alert_rules_on_metrics_pirqa_defines(services: dict) -> None:
    config = yaml.safe_load((ROOT / "deploy" / "prometheus.yml").read_text())
    assert config["rule_files"] == ["/etc/prometheus/alerts.yml"]
    assert "./deploy/alerts.yml:/etc/prometheus/alerts.yml:ro" in \
        services["prometheus"]["volumes"]
    rules = yaml.safe_load((ROOT / "deploy" / "alerts.yml").read_text())
    alerts = {r["alert"]: r for g in rules["groups"] for r in g["rules"]}
    assert {"PirqaJobFailureRateHigh", "PirqaQueueStalled", "PirqaWorkerDown",
            "PirqaDiskFillingUp"} <= set(alerts)
    used = set(re.findall(r"\bpirqa_[a-z_]+", " ".join(r["expr"] for r in alerts.values())))
    assert used and used <= metrics.metric_names(), used - metrics.metric_names()
    for rule in alerts.values():
        assert rule["for"] and rule["labels"]["severity"] in ("warning", "critical")


# ------------------------------------------- issue 15, round two: limits and Alertmanager


def _size(text: str) -> int:
    """Bytes of a compose memory size (``512m``, ``2g``)."""
    number, unit = re.fullmatch(r"(\d+(?:\.\d+)?)([kmg]?)b?", str(text).lower()).groups()
    return int(float(number) * 1024 ** " kmg".index(unit or " "))


def _default(value: object) -> str:
    """A compose value with its ``${VAR:-default}`` resolved to the default."""
    return re.sub(r"^\$\{[A-Z_]+:-(.*)\}$", r"\1", str(value))


def test_every_service_has_cpu_and_memory_limits(services: dict) -> None:
    limits = {}
    for name, svc in services.items():
        lim = svc.get("deploy", {}).get("resources", {}).get("limits")
        assert lim and {"cpus", "memory"} <= set(lim), f"{name} has no CPU and memory limits"
        cpus, memory = float(_default(lim["cpus"])), _size(_default(lim["memory"]))
        assert 0 < cpus <= 16 and 128 * 1024**2 <= memory <= 64 * 1024**3, (name, lim)
        limits[name] = cpus, memory
    # a worker gets a core per task it runs at once, the API one per API process
    for name, svc in services.items():
        cmd = svc.get("command", [])
        for flag in ("--concurrency", "--api-workers"):
            if flag in cmd:
                assert limits[name][0] >= int(cmd[cmd.index(flag) + 1]), name
    # the projector holds two jobs of the largest cloud a job may read
    from pirqa.config import Settings

    per_point = (2.19e9 - 345e6) / 20e6  # finding 2: 20 M decoded points, 345 MB -> 2.19 GB
    assert limits["projector"][1] >= 2 * Settings().max_job_points * per_point
    # the GPU services keep their device reservations beside the limits
    for name in ("inferencer", "trainer-gpu", "trainer-multigpu"):
        assert services[name]["deploy"]["resources"]["reservations"]["devices"]


def test_redis_stays_under_its_limit_and_never_evicts_a_message(services: dict) -> None:
    cmd = services["redis"]["command"]
    maxmemory = _size(cmd[cmd.index("--maxmemory") + 1])
    limit = _size(services["redis"]["deploy"]["resources"]["limits"]["memory"])
    assert maxmemory <= 0.8 * limit
    assert cmd[cmd.index("--maxmemory-policy") + 1] == "noeviction"


def test_prometheus_sends_its_alerts_to_the_alertmanager_service(services: dict) -> None:
    config = yaml.safe_load((ROOT / "deploy" / "prometheus.yml").read_text())
    targets = [t for am in config["alerting"]["alertmanagers"]
               for sc in am["static_configs"] for t in sc["targets"]]
    assert targets == ["alertmanager:9093"]
    am = services["alertmanager"]
    assert services["prometheus"]["depends_on"]["alertmanager"] == {
        "condition": "service_healthy"}
    command = " ".join(am["command"])
    assert "--config.file=/etc/alertmanager/alertmanager.yml" in command
    assert "--web.listen-address=:9093" in command and "9093" in str(am["healthcheck"]["test"])
    assert "./deploy/alertmanager.yml:/etc/alertmanager/alertmanager.yml:ro" in am["volumes"]
    assert any(v.endswith(":/alertmanager") for v in am["volumes"])  # silences survive
    assert "--storage.path=/alertmanager" in command
    assert am["read_only"] is True and "/tmp" in am["tmpfs"]


def test_alertmanager_routes_every_alert_to_a_defined_receiver(services: dict) -> None:
    config = yaml.safe_load((ROOT / "deploy" / "alertmanager.yml").read_text())
    receivers = {r["name"]: r for r in config["receivers"]}
    route = config["route"]
    used = {route["receiver"]} | {r["receiver"] for r in route.get("routes", [])}
    assert used <= set(receivers), used - set(receivers)
    assert {"alertname", "job"} <= set(route["group_by"])
    # every severity of the alert rules has its route (and nothing is routed to nowhere)
    rules = yaml.safe_load((ROOT / "deploy" / "alerts.yml").read_text())
    severities = {r["labels"]["severity"] for g in rules["groups"] for r in g["rules"]}
    routed = {m.split("=", 1)[1].strip('"') for r in route["routes"] for m in r["matchers"]
              if m.startswith("severity=")}
    assert severities == routed == {"warning", "critical"}
    for receiver in receivers.values():
        hooks = receiver.get("webhook_configs", [])
        assert hooks, f"receiver {receiver['name']} sends nowhere"
        for hook in hooks:
            # the URL carries the receiver's token: read from the file the entrypoint
            # writes from PIRQA_ALERT_WEBHOOK_URL, never written in the config
            assert "url" not in hook and hook["url_file"] == "/tmp/webhook-url"
            assert "> /tmp/webhook-url" in " ".join(services["alertmanager"]["command"])
    env = services["alertmanager"]["environment"]
    assert re.fullmatch(r"\$\{PIRQA_ALERT_WEBHOOK_URL:\?[^}]+\}", env["PIRQA_ALERT_WEBHOOK_URL"])
