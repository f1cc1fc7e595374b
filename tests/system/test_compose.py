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
        router_endpoint="tls/zenoh:7447", api_host="0.0.0.0", models_dir="/data/models",
        data_dir="/data/demonstrations", console="web", web_host="0.0.0.0",
        api_url="http://model-training:8000", security_dir="/secrets",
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
    assert compose["services"]["zenoh"]["ports"] == ["127.0.0.1:7447:7447"]


def test_every_port_is_published_on_loopback_only(compose: dict) -> None:
    published = {name: service.get("ports", []) for name, service in compose["services"].items()}
    assert sorted(p for ports in published.values() for p in ports) == [
        "127.0.0.1:7447:7447", "127.0.0.1:8000:8000", "127.0.0.1:8080:8080"]


def test_the_router_reads_the_generated_configuration(compose: dict) -> None:
    router = compose["services"]["zenoh"]
    assert router["command"] == ["-c", "/config/router.json5"]
    assert router["volumes"] == ["./secrets/router:/config:ro"]


def test_each_service_mounts_only_its_own_secrets_and_logs_in_over_tls(compose: dict) -> None:
    for name, argv in service_commands(compose_settings()).items():
        if name == "zenoh-router":
            continue
        volumes = compose["services"][name]["volumes"]
        secrets = [v for v in volumes if v.startswith("./secrets")]
        assert secrets == [f"./secrets/{name}:/secrets/{name}:ro"], name
        assert argv[argv.index("--credentials") + 1] == f"/secrets/{name}/credentials"
        assert argv[argv.index("--tls-root-ca") + 1] == f"/secrets/{name}/ca.pem"
        assert argv[argv.index("--connect") + 1].startswith("tls/")
        assert argv[argv.index("--mode") + 1] == "client"


def test_rest_port_and_data_volume_are_consistent(compose: dict) -> None:
    training = compose["services"]["model-training"]
    command = training["command"]
    port = command[command.index("--port") + 1]
    assert f"127.0.0.1:{port}:{port}" in training["ports"]
    assert command[command.index("--host") + 1] == "0.0.0.0"  # reachable through the published port
    mounts = {m.split(":")[1] for m in training["volumes"] if not m.startswith("./secrets")}
    assert {"/data"} == mounts
    for flag in ("--models-dir", "--data-dir"):
        assert command[command.index(flag) + 1].startswith("/data/")
    assert "TELEASSIST_API_TOKEN" in training["environment"]


def test_the_dockerfile_installs_what_the_commands_run() -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "FROM python:3.11" in dockerfile
    for needed in ("COPY shared", "COPY services", "pip install ."):
        assert needed in dockerfile


def test_the_documented_certs_command_makes_the_router_configuration_compose_mounts(tmp_path: Path) -> None:
    import json

    import zenoh

    from services.cli import main

    assert main(["certs", "--out", str(tmp_path / "secrets"), "--mount-dir", "/config"]) == 0
    path = tmp_path / "secrets" / "router" / "router.json5"
    text = path.read_text()
    config = zenoh.Config.from_json5(text)  # zenohd reads the same JSON5
    assert json.loads(config.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")) == "/config/users.txt"
    assert json.loads(config.get_json("transport/link/tls/listen_certificate")) == "/config/cert.pem"
    assert json.loads(config.get_json("access_control/default_permission")) == "deny"
    for name in ("users.txt", "cert.pem", "key.pem", "ca.pem"):
        assert (path.parent / name).is_file()
    for name in service_commands(compose_settings()):
        if name != "zenoh-router":
            assert (tmp_path / "secrets" / name / "credentials").is_file()
            assert (tmp_path / "secrets" / name / "ca.pem").is_file()
