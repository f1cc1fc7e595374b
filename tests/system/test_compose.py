"""docker-compose.yml runs the same service commands as the local launcher (services/stack.py)."""

from __future__ import annotations

from importlib.metadata import version
from pathlib import Path

import pytest
import yaml

from services.stack import MODULES, StackSettings, service_commands

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def compose_settings() -> StackSettings:
    return StackSettings(
        router_endpoint="tcp/zenoh:7447", api_host="0.0.0.0", models_dir="/data/models",
        data_dir="/data/demonstrations", console="web", web_host="0.0.0.0",
        api_url="http://model-training:8000",
    )


def test_every_service_is_in_compose_with_the_launcher_command(compose: dict) -> None:
    expected = service_commands(compose_settings())
    services = compose["services"]
    assert set(services) == {"zenoh", *(n for n in expected if n != "zenoh-router")}
    for name, argv in expected.items():
        if name == "zenoh-router":
            continue  # compose uses the eclipse/zenoh image instead of the Python router
        command = services[name]["command"]
        assert command[:3] == ["python", "-m", MODULES[name]], name
        assert command[3:] == argv, name


def test_the_router_image_matches_the_python_package(compose: dict) -> None:
    image = compose["services"]["zenoh"]["image"]
    assert image == f"eclipse/zenoh:{version('eclipse-zenoh')}"
    assert "7447:7447" in compose["services"]["zenoh"]["ports"]


def test_rest_port_and_data_volume_are_consistent(compose: dict) -> None:
    training = compose["services"]["model-training"]
    command = training["command"]
    port = command[command.index("--port") + 1]
    assert f"{port}:{port}" in training["ports"]
    assert command[command.index("--host") + 1] == "0.0.0.0"  # reachable through the published port
    mounts = {m.split(":")[1] for m in training["volumes"]}
    assert {"/data"} == mounts
    for flag in ("--models-dir", "--data-dir"):
        assert command[command.index(flag) + 1].startswith("/data/")
    assert "TELEASSIST_API_TOKEN" in training["environment"]


def test_the_dockerfile_installs_what_the_commands_run() -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "FROM python:3.11" in dockerfile
    for needed in ("COPY shared", "COPY services", "pip install ."):
        assert needed in dockerfile
