"""The infra stack against the code: prefect.yaml, infra/docker-compose.yml and infra/Dockerfile.worker.

Every entrypoint imports and is a flow, every parameter matches its flow's signature (required ones given),
every environment variable is read by the code or is a setting of the tool it configures, the pool, paths,
ports and version pins agree with each other, with the code and with the installed packages.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import re
import shlex
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
PREFECT_YAML = yaml.safe_load((ROOT / "prefect.yaml").read_text())
COMPOSE = yaml.safe_load((ROOT / "infra" / "docker-compose.yml").read_text())
DOCKERFILE = (ROOT / "infra" / "Dockerfile.worker").read_text()
SOURCES = "\n".join(p.read_text() for d in ("spotter", "flows", "catalog", "tasks") for p in (ROOT / d).rglob("*.py"))
POOL = "spotter"
OLD_KEY_NAMES = ("GSV_API_KEY", "GOOGLE_MAPS_API_KEY")
# images we do not build: their variables are theirs (documented by the image)
THIRD_PARTY_ENV = {
    "postgres": {"POSTGRES_USER", "POSTGRES_PASSWORD", "POSTGRES_DB"},
    "minio": {"MINIO_ROOT_USER", "MINIO_ROOT_PASSWORD"},
}
# standard AWS SDK variables, read by s3fs/botocore for s3:// catalogs and mirrors
AWS_ENV = {"AWS_ENDPOINT_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"}


def _flow(entrypoint: str):
    path, attr = entrypoint.split(":")
    assert (ROOT / path).is_file(), f"entrypoint file {path} missing"
    module = importlib.import_module("spotter." + path.removesuffix(".py").replace("/", "."))
    return getattr(module, attr)


def _deploy_outputs(monkeypatch, tmp_path) -> dict:
    from spotter.flows.serve import deploy_environment

    monkeypatch.setenv("SPOTTER_CATALOG", str(tmp_path / "cat"))
    for var in ("SPOTTER_BUNDLE_OUT", "SPOTTER_DASK_ADDRESS"):
        monkeypatch.delenv(var, raising=False)
    return {step_id(s): deploy_environment() for s in PREFECT_YAML["build"]}


def step_id(step: dict) -> str:
    ((name, args),) = step.items()
    importlib.import_module(name.rsplit(".", 1)[0])  # the step function imports
    return args["id"]


def test_prefect_yaml_entrypoints_parameters_and_pools(monkeypatch, tmp_path):
    from prefect import Flow
    from prefect.client.schemas.schedules import CronSchedule
    from prefect.utilities.templating import apply_values

    outputs = _deploy_outputs(monkeypatch, tmp_path)
    assert outputs["env"] == {
        "catalog": str((tmp_path / "cat").resolve()),
        "bundle_out": str((tmp_path / "bundles" / "latest.bundle").resolve()),
        "dask_address": None,
    }
    names = []
    for dep in PREFECT_YAML["deployments"]:
        flow = _flow(dep["entrypoint"])
        assert isinstance(flow, Flow), dep["entrypoint"]
        params = dep["parameters"]
        props = flow.parameters.properties
        assert set(params) <= set(props), (dep["name"], set(params) - set(props))
        assert set(flow.parameters.required or []) <= set(params), dep["name"]
        resolved = apply_values(params, outputs)
        assert "{{" not in str(resolved)
        flow.validate_parameters(resolved)  # types match the signature
        for sched in dep.get("schedules", []):
            CronSchedule(cron=sched["cron"], timezone=sched["timezone"])
        assert dep["work_pool"]["name"] == POOL
        names.append(dep["name"])
    assert names == ["nightly-refresh", "weekly-bundle", "build-region"]


def test_prefect_yaml_carries_no_machine_paths_and_limits_refreshes():
    from spotter.flows.serve import one_at_a_time

    text = yaml.safe_dump(PREFECT_YAML["deployments"])
    assert not re.search(r"(?m)(: |- )['\"]?/", text), "an absolute path in a deployment"
    assert "pull" not in PREFECT_YAML  # Prefect's default: the folder `prefect deploy` ran in
    limit = one_at_a_time()
    by_name = {d["name"]: d for d in PREFECT_YAML["deployments"]}
    for name in ("nightly-refresh", "weekly-bundle"):
        cfg = by_name[name]["concurrency_limit"]
        assert (cfg["limit"], cfg["collision_strategy"]) == (limit.limit, limit.collision_strategy.value)
    assert by_name["build-region"]["entrypoint"] == "flows/run.py:build_on_dask"  # Dask, not threads


def test_served_deployments_never_collide_with_prefect_yaml(tmp_path):
    from spotter.catalog.folder import Catalog
    from spotter.catalog.tuf_repo import init_repository
    from spotter.flows.serve import deployments

    Catalog.create(tmp_path / "cat")
    init_repository(tmp_path / "cat", tmp_path / "root.pem")  # the repository signs the bundles
    served = deployments(str(tmp_path / "cat"), bundle_out=str(tmp_path / "b.bundle"), bundle_bbox="0,0,1,1")
    pool = {(_flow(d["entrypoint"]).name, d["name"]) for d in PREFECT_YAML["deployments"]}
    assert {(d.flow_name, d.name) for d in served} == {
        ("refresh-stale", "serve-refresh"),
        ("ship-bundle", "serve-bundle"),
    }
    assert not pool & {(d.flow_name, d.name) for d in served}
    assert all(d.work_pool_name is None for d in served)


def test_versions_pinned_alike():
    prefect = importlib.metadata.version("prefect")
    assert PREFECT_YAML["prefect-version"] == prefect
    assert COMPOSE["services"]["prefect-server"]["image"] == f"prefecthq/prefect:{prefect}-python3.11"
    assert DOCKERFILE.startswith("#") and "FROM python:3.11-slim" in DOCKERFILE
    for dist in ("prefect", "prefect-dask", "dask"):
        pins = set(re.findall(rf"(?<![\w-]){re.escape(dist)}(?:\[[a-z]+\])?==([0-9][0-9a-z.]*)", DOCKERFILE))
        assert pins == {importlib.metadata.version(dist)}, (dist, pins)
    torch = re.findall(r"torch==([0-9.]+)", DOCKERFILE)
    assert torch == [importlib.metadata.version("torch").split("+")[0]]


def _env(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: str(v) for k, v in env.items()}


def test_every_environment_variable_is_read_somewhere(monkeypatch):
    from prefect.settings import Settings

    for name, service in COMPOSE["services"].items():
        for var, value in _env(service).items():
            if var in THIRD_PARTY_ENV.get(name, set()) or var in AWS_ENV:
                continue
            if var.startswith("PREFECT_"):  # a real Prefect setting: setting it changes Prefect's settings
                value = re.sub(r"\$\{[^}]*\}", "x", value)
                monkeypatch.setenv(var, value)
                seen = {str(v).lower() for v in Settings().to_environment_variables(exclude_unset=True).values()}
                assert value.lower() in seen, f"{name}: {var} is not a Prefect setting"
                continue
            if var == "DASK_TEMPORARY_DIRECTORY":  # dask config `temporary-directory`, also set by flows.runtime
                assert f'"{var}"' in SOURCES
                continue
            assert var.startswith("SPOTTER_") and f'"{var}"' in SOURCES, f"{name}: {var} is read by nothing"
    text = "\n".join(
        (ROOT / p).read_text()
        for p in ("infra/docker-compose.yml", "infra/Dockerfile.worker", "prefect.yaml", "docs/operations.md")
    )
    for old in OLD_KEY_NAMES:
        assert old not in text.replace(f"{old} ", "").replace(f"`{old}`", ""), old  # only named as refused


def test_compose_services_pool_secret_health_and_order():
    services = COMPOSE["services"]
    env = _env(services["prefect-worker"])
    from spotter.flows.runtime import CATALOG_ENV

    # the pool: created and deployed by the one-shot service, worked by the worker, named in prefect.yaml
    deploy = shlex.split(services["prefect-deploy"]["command"])
    assert deploy[:2] == ["sh", "-c"]
    steps = [shlex.split(s) for s in deploy[2].split("&&")]
    assert steps == [
        ["prefect", "work-pool", "create", POOL, "--type", "process", "--overwrite"],
        ["prefect", "deploy", "--all"],
    ]
    assert services["prefect-deploy"]["restart"] == "no"
    worker = shlex.split(services["prefect-worker"]["command"])
    assert worker[:3] == ["prefect", "worker", "start"] and worker[worker.index("--pool") + 1] == POOL
    # the worker waits for a healthy server and for the deployments
    assert services["prefect-worker"]["depends_on"]["prefect-server"] == {"condition": "service_healthy"}
    assert services["prefect-worker"]["depends_on"]["prefect-deploy"] == {"condition": "service_completed_successfully"}
    # health checks where others wait for health; restart policies on every long-running service
    for name, service in services.items():
        for dep, cond in (service.get("depends_on") or {}).items():
            if cond == {"condition": "service_healthy"}:
                assert "healthcheck" in services[dep], f"{name} waits for {dep}, which has no health check"
        if name != "prefect-deploy":
            assert service.get("restart") == "unless-stopped", name
    # bundles are signed by the catalog's TUF repository (its online keys on the data volume): no signing-key secret
    assert "secrets" not in COMPOSE and not any("secrets" in service for service in services.values())
    assert not any("KEY" in var and "BUNDLE" in var for var in env)
    # the catalog and bundles live on the shared volume that every process writing tiles mounts
    assert env[CATALOG_ENV].startswith("/data/") and env["SPOTTER_BUNDLE_OUT"].startswith("/data/")
    for name in ("dask-worker", "prefect-worker"):
        assert "spotter-data:/data" in services[name]["volumes"]
    # the scheduler the runs use is the one the compose file starts
    sched = shlex.split(services["dask-scheduler"]["command"])
    port = sched[sched.index("--port") + 1]
    assert env["SPOTTER_DASK_ADDRESS"] == f"tcp://dask-scheduler:{port}"
    assert shlex.split(services["dask-worker"]["command"])[2] == env["SPOTTER_DASK_ADDRESS"]
    # host ports only on loopback
    for name, service in services.items():
        for mapping in service.get("ports", []):
            assert mapping.startswith("127.0.0.1:"), (name, mapping)
    # pinned images; ours is built from this repository (infra/Dockerfile.worker)
    ours = {s["image"] for s in services.values() if "build" in s}
    assert ours == {"spotter-worker"}
    for name, service in services.items():
        image = service["image"]
        assert image in ours or (":" in image and not image.endswith(":latest")), (name, image)


def test_dockerfile_paths_and_working_directory():
    services = COMPOSE["services"]
    build = services["dask-scheduler"]["build"]
    assert (ROOT / "infra" / build["context"] / build["dockerfile"]).resolve() == ROOT / "infra" / "Dockerfile.worker"
    for src in re.findall(r"(?m)^COPY (.+) \S+$", DOCKERFILE):
        for path in src.split():
            assert (ROOT / path).exists(), f"COPY {path}: not in the repository"
    (workdir,) = re.findall(r"(?m)^WORKDIR (\S+)$", DOCKERFILE)
    for name in ("prefect-deploy", "prefect-worker"):
        assert services[name]["working_dir"] == workdir
    for dep in PREFECT_YAML["deployments"]:  # the entrypoints are in the image, under the working directory
        top = dep["entrypoint"].split("/")[0]
        assert re.search(rf"(?m)^COPY {top} \./{top}$", DOCKERFILE), top
    assert re.search(r"(?m)^COPY prefect.yaml \./$", DOCKERFILE)
    # what `pip install .` reads to lay out the packages (setup.py maps catalog/tasks/flows under spotter.)
    (meta,) = re.findall(r"(?m)^COPY (.+) \./$", DOCKERFILE)[:1]
    assert {"pyproject.toml", "setup.py"} <= set(meta.split())
