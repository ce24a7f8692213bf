"""docker-compose.yml and the Dockerfile cannot run here (no Docker engine), so their
contract is checked statically: Redis with AOF and noeviction, an S3-compatible store on a
volume, /readyz healthchecks, a scalable worker on the API's queue, stateless api and worker
containers (no volume, read-only root, the bucket for every file), limits that satisfy the
settings, and commands that resolve to real entry points."""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
from pathlib import Path
from typing import Any

import pytest

from autoragdoll.service.serve import add_serve_parser
from autoragdoll.service.settings import Settings

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "Dockerfile"
_DURATION = re.compile(r"^(\d+(?:\.\d+)?)(ms|s|m|h)$")
_DURATION_S = {"ms": 0.001, "s": 1.0, "m": 60.0, "h": 3600.0}


def mini_yaml(text: str) -> Any:
    """The YAML subset compose files here use: block mappings and sequences, JSON-style flow
    sequences (may span lines), quoted and plain scalars, ``&anchor`` / ``*alias``, comments.
    Used when PyYAML is not installed (it is not a dependency). Booleans are true/false."""
    lines = []
    for raw in text.splitlines():
        stripped = _strip_comment(raw).rstrip()
        if stripped.strip():
            lines.append((len(stripped) - len(stripped.lstrip()), stripped.strip()))
    anchors: dict[str, Any] = {}
    value, _ = _block(lines, 0, lines[0][0], anchors)
    return value


def _strip_comment(line: str) -> str:
    quote = ""
    for i, c in enumerate(line):
        if quote:
            quote = "" if c == quote else quote
        elif c in "'\"":
            quote = c
        elif c == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i]
    return line


def _block(lines: list[tuple[int, str]], i: int, indent: int, anchors: dict[str, Any]
           ) -> tuple[Any, int]:
    """The mapping or sequence whose entries start at ``indent``, from line ``i``."""
    is_seq = lines[i][1].startswith("- ")
    out: Any = [] if is_seq else {}
    while i < len(lines) and lines[i][0] == indent:
        text = lines[i][1]
        if is_seq:
            out.append(_scalar(text[2:].strip(), anchors))
            i += 1
            continue
        key, _, rest = text.partition(":")
        rest = rest.strip()
        anchor = None
        if rest.startswith("&"):
            anchor, _, rest = rest.partition(" ")
            anchor, rest = anchor[1:], rest.strip()
        if rest.startswith("["):
            while rest.count("[") > rest.count("]"):
                i += 1
                rest += " " + lines[i][1]
            value: Any = json.loads(rest)
            i += 1
        elif rest:
            value, i = _scalar(rest, anchors), i + 1
        elif i + 1 < len(lines) and lines[i + 1][0] > indent:
            value, i = _block(lines, i + 1, lines[i + 1][0], anchors)
        else:
            value, i = None, i + 1
        if anchor:
            anchors[anchor] = value
        out[key.strip()] = value
    return out, i


def _scalar(text: str, anchors: dict[str, Any]) -> Any:
    if text.startswith("*"):
        return anchors[text[1:]]
    if text[0] in "'\"" and text[-1] == text[0]:
        return text[1:-1]
    if re.fullmatch(r"-?\d+", text):
        return int(text)
    if text in ("true", "false"):
        return text == "true"
    return text


def load_compose(text: str) -> Any:
    try:
        import yaml
    except ImportError:
        return mini_yaml(text)
    return yaml.safe_load(text)


def seconds(duration: str) -> float:
    match = _DURATION.match(str(duration))
    assert match, f"not a compose duration: {duration!r}"
    return float(match.group(1)) * _DURATION_S[match.group(2)]


def flag(command: list[str], name: str) -> str | None:
    """Value of ``name VALUE`` or ``name=VALUE`` in an argv list."""
    for i, arg in enumerate(command):
        if arg == name and i + 1 < len(command):
            return command[i + 1]
        if arg.startswith(name + "="):
            return arg.split("=", 1)[1]
    return None


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return load_compose(COMPOSE.read_text())


@pytest.fixture(scope="module")
def services(compose: dict[str, Any]) -> dict[str, Any]:
    assert set(compose["services"]) == {"redis", "s3", "api", "worker"}
    return compose["services"]


def test_mini_yaml_reads_the_subset_like_pyyaml() -> None:
    doc = ('x: &e\n  A: "1"\n  B: \'[]\'\ns:\n  r:\n    command: ["a", "--b",\n      "c # d"]\n'
           '    env: *e\n    n: 3  # comment\n    v:\n      - "x:/y"\n      - z\n    ro: true\n')
    assert mini_yaml(doc) == {"x": {"A": "1", "B": "[]"}, "s": {"r": {
        "command": ["a", "--b", "c # d"], "env": {"A": "1", "B": "[]"}, "n": 3,
        "v": ["x:/y", "z"], "ro": True}}}
    try:
        import yaml
    except ImportError:
        return
    assert mini_yaml(COMPOSE.read_text()) == yaml.safe_load(COMPOSE.read_text())


def test_redis_keeps_every_accepted_job(services: dict[str, Any]) -> None:
    redis = services["redis"]
    cmd = redis["command"]
    assert cmd[0] == "redis-server"
    assert flag(cmd, "--appendonly") == "yes"
    assert flag(cmd, "--maxmemory-policy") == "noeviction"
    assert flag(cmd, "--appendfsync") in ("always", "everysec")
    assert any(v.split(":")[1] == "/data" for v in redis["volumes"]), "AOF must be on a volume"
    assert "ping" in redis["healthcheck"]["test"]


def test_api_and_worker_share_settings_queue_and_the_bucket(
        compose: dict[str, Any], services: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    api, worker, s3 = services["api"], services["worker"], services["s3"]
    assert api["environment"] == worker["environment"]
    env = {k: str(v) for k, v in api["environment"].items()}
    assert env["AUTORAGDOLL_REDIS_URL"].startswith("redis://redis:")
    for key in [k for k in os.environ if k.startswith(("AUTORAGDOLL_", "AWS_"))]:
        monkeypatch.delenv(key)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    settings = Settings()  # as the containers read it
    assert not settings.embedded  # validators passed: soft < hard < visibility timeout
    assert flag(worker["command"], "-Q") == settings.queue
    assert settings.artifact_store and settings.s3_bucket
    s3_port = flag(s3["command"], "-s3.port")
    assert settings.s3_endpoint_url == f"http://s3:{s3_port}"
    assert env["AWS_ACCESS_KEY_ID"] and env["AWS_SECRET_ACCESS_KEY"]
    assert env["AWS_ACCESS_KEY_ID"] == s3["environment"]["AWS_ACCESS_KEY_ID"]
    assert env["AWS_SECRET_ACCESS_KEY"] == s3["environment"]["AWS_SECRET_ACCESS_KEY"]
    for service in (api, worker):  # stateless: nothing of theirs outlives the container
        assert "volumes" not in service
        assert service["read_only"] is True
        assert service["tmpfs"] == ["/tmp"] and str(settings.data_dir).startswith("/tmp/")
        assert service["depends_on"]["s3"]["condition"] == "service_healthy"
    assert seconds(worker["stop_grace_period"]) > settings.hard_time_limit_s


def test_s3_store_keeps_its_objects_on_a_volume(compose: dict[str, Any],
                                                services: dict[str, Any]) -> None:
    s3 = services["s3"]
    assert s3["image"].startswith("chrislusf/seaweedfs:")
    cmd = s3["command"]
    assert cmd[0] == "server" and "-s3" in cmd
    data = flag(cmd, "-dir")
    volume = next(v.split(":")[0] for v in s3["volumes"] if v.split(":")[1] == data)
    assert volume in compose["volumes"], "the store's data must be a named volume"
    assert "8333" in " ".join(s3["healthcheck"]["test"])


def test_api_is_ready_only_when_its_dependencies_are(services: dict[str, Any]) -> None:
    api = services["api"]
    probe = " ".join(api["healthcheck"]["test"])
    assert "/readyz" in probe and ":8000/" in probe
    assert api["depends_on"]["redis"]["condition"] == "service_healthy"
    assert api["depends_on"]["s3"]["condition"] == "service_healthy"
    assert seconds(api["healthcheck"]["timeout"]) < seconds(api["healthcheck"]["interval"])
    assert any(str(p).endswith(":8000") for p in api["ports"])
    cmd = api["command"]
    assert cmd[:2] == ["autoragdoll", "serve"]
    parser = argparse.ArgumentParser()
    add_serve_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(cmd[1:])
    assert args.no_worker and args.host == "0.0.0.0" and args.port == 8000


def test_worker_scales_out(services: dict[str, Any]) -> None:
    worker = services["worker"]
    assert "container_name" not in worker and "ports" not in worker  # --scale worker=N works
    assert int(worker["deploy"]["replicas"]) >= 1
    assert worker["image"] == services["api"]["image"]
    cmd = worker["command"]
    assert cmd[:4] == ["celery", "-A", "autoragdoll.worker.celery_app", "worker"]
    assert (REPO / "worker" / "celery_app.py").is_file()
    assert flag(cmd, "--pool") == "prefork" and flag(cmd, "--concurrency") == "1"
    assert "hostname" not in " ".join(cmd)  # default node name celery@$HOSTNAME, pinged below
    probe = worker["healthcheck"]["test"]
    assert probe[0] == "CMD-SHELL" and "inspect ping -d celery@$$HOSTNAME" in probe[1]
    assert worker["depends_on"]["redis"]["condition"] == "service_healthy"


def test_dockerfile_builds_one_image_for_api_and_worker() -> None:
    lines = [ln.strip() for ln in DOCKERFILE.read_text().splitlines()
             if ln.strip() and not ln.lstrip().startswith("#")]
    assert lines[0].startswith("FROM python:3.11")
    copied = {shlex.split(ln)[1] for ln in lines if ln.startswith("COPY ")}
    assert {"pipeline", "service", "worker"} <= copied
    assert any(ln.startswith("RUN pip install") for ln in lines)
    user = next(ln.split()[1] for ln in lines if ln.startswith("USER "))
    assert user not in ("root", "0")
    cmd = json.loads(next(ln for ln in lines if ln.startswith("CMD ")).removeprefix("CMD "))
    assert cmd[:2] == ["autoragdoll", "serve"]
    assert 'autoragdoll = "autoragdoll.service.cli:main"' in (REPO / "pyproject.toml").read_text()
