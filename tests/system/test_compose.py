"""docker-compose.yml runs the same service commands as the local launcher (services/stack.py), per site."""

from __future__ import annotations

from importlib.metadata import version
from pathlib import Path

import pytest
import yaml

from teleassist_services.stack import MODULES, SITES, StackSettings, service_commands

ROOT = Path(__file__).resolve().parents[2]
#: Profile -> (its router's compose service, compose service name of each of the site's services, if not its own)
PROFILES = {"all": ("zenoh", {}), "robot": ("zenoh", {}),
            "operator": ("zenoh-operator", {"operator-console": "operator-site-console"})}


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def compose_settings(site: str = "all") -> StackSettings:
    operator = site == "operator"
    return StackSettings(
        router_endpoint=f"tls/{PROFILES[site][0]}:7447", api_host="0.0.0.0", models_dir="/data/models",
        data_dir="/data/demonstrations", console="web", web_host="0.0.0.0", security_dir="/secrets",
        api_url="${TELEASSIST_API_URL:-http://model-training:8000}" if operator else "http://model-training:8000",
        site=site,
    )


def compose_services() -> dict[str, tuple[str, list[str]]]:
    """Compose service -> (stack service, its argv after ``python -m <module>``), over every profile."""
    services = {}
    for site, (_, names) in PROFILES.items():
        for name, argv in service_commands(compose_settings(site)).items():
            if name != "zenoh-router":  # compose runs the eclipse/zenoh image instead of the Python router
                services[names.get(name, name)] = (name, argv)
    return services


@pytest.mark.parametrize("site", sorted(PROFILES))
def test_each_profile_runs_its_site_with_the_launcher_commands(compose: dict, site: str) -> None:
    router, names = PROFILES[site]
    in_profile = {name for name, service in compose["services"].items() if site in service["profiles"]}
    assert in_profile == {router, *(names.get(name, name) for name in SITES[site])}
    for name, argv in service_commands(compose_settings(site)).items():
        if name == "zenoh-router":
            continue
        command = compose["services"][names.get(name, name)]["command"]
        assert command[:3] == ["python", "-m", MODULES[name]], name
        assert command[3:] == argv, name


def test_without_a_profile_compose_runs_the_single_stack() -> None:
    assert (ROOT / ".env").read_text().splitlines()[-1] == "COMPOSE_PROFILES=all"


def test_the_router_images_match_the_python_package(compose: dict) -> None:
    for router, host_port in (("zenoh", 7447), ("zenoh-operator", 7448)):
        assert compose["services"][router]["image"] == f"eclipse/zenoh:{version('eclipse-zenoh')}"
        assert compose["services"][router]["ports"] == [f"127.0.0.1:{host_port}:7447"]


def test_every_port_is_published_on_loopback_only(compose: dict) -> None:
    published = {name: service.get("ports", []) for name, service in compose["services"].items()}
    assert sorted(p for ports in published.values() for p in ports) == [
        "127.0.0.1:7447:7447", "127.0.0.1:7448:7447", "127.0.0.1:8000:8000", "127.0.0.1:8080:8080",
        "127.0.0.1:8080:8080"]  # the console of the single stack and the operator site's: never both


def test_the_routers_read_the_generated_configurations(compose: dict) -> None:
    for router, folder in (("zenoh", "router"), ("zenoh-operator", "operator-router")):
        assert compose["services"][router]["command"] == ["-c", "/config/router.json5"]
        assert compose["services"][router]["volumes"] == [f"./secrets/{folder}:/config:ro"]


def test_each_service_mounts_only_its_own_secrets_and_logs_in_over_tls(compose: dict) -> None:
    for service, (name, argv) in compose_services().items():
        volumes = compose["services"][service]["volumes"]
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

    from teleassist_services.cli import main

    assert main(["certs", "--out", str(tmp_path / "secrets"), "--mount-dir", "/config"]) == 0
    for folder, connect in (("router", None), ("operator-router", ["tls/zenoh:7447"])):
        path = tmp_path / "secrets" / folder / "router.json5"
        config = zenoh.Config.from_json5(path.read_text())  # zenohd reads the same JSON5
        assert json.loads(config.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
        assert json.loads(config.get_json("connect/endpoints") or "null") in (connect, [])
        assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")) == "/config/users.txt"
        assert json.loads(config.get_json("transport/link/tls/listen_certificate")) == "/config/cert.pem"
        assert json.loads(config.get_json("access_control/default_permission")) == "deny"
        for name in ("users.txt", "cert.pem", "key.pem", "ca.pem"):
            assert (path.parent / name).is_file()
    for service, (name, _) in compose_services().items():
        assert (tmp_path / "secrets" / name / "credentials").is_file(), service
        assert (tmp_path / "secrets" / name / "ca.pem").is_file(), service
