"""The wheel installs anywhere: built from the checkout and installed into a new virtual environment outside it, it
holds every package, the console's files and the shipped models, and its `teleassist up`, started in an empty
directory, serves the shipped model from the per-user store, writes nothing where it runs and stops on SIGINT.
The new environment reaches this interpreter's dependencies through a .pth file (``venv --system-site-packages``
would reach the base interpreter's, which lack them), so nothing is downloaded but the build backend."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import time
import zipfile
from pathlib import Path

import httpx
import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
BUILD_INPUTS = ("pyproject.toml", "README.md", "shared", "services", "models")  # what the Dockerfile copies too
LOCAL_FILES = shutil.ignore_patterns("__pycache__", "*.egg-info", "active.json", ".*.tmp")  # a checkout's own


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _packages() -> list[str]:
    """Every package of the checkout, as its dotted import name."""
    roots = {"teleassist": REPO / "shared" / "teleassist", "teleassist_services": REPO / "services"}
    return sorted(".".join((name, *init.parent.relative_to(root).parts))
                  for name, root in roots.items() for init in root.rglob("__init__.py"))


def _shipped() -> list[str]:
    """The shipped files, as wheel paths: the models (without a checkout's active.json) and the console's page."""
    models = [f"teleassist/{p.relative_to(REPO).as_posix()}" for p in (REPO / "models").glob("*/v*.json")]
    static = [f"teleassist_services/{p.relative_to(REPO / 'services').as_posix()}"
              for p in (REPO / "services/operator_console/static").iterdir()]
    return sorted(models + static)


@pytest.fixture(scope="module")
def venv(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    """A new virtual environment with the wheel installed, and the wheel's file names."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # a copy: the build writes build/ and *.egg-info next to pyproject.toml
    src.mkdir()
    for name in BUILD_INPUTS:
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, src / name, ignore=LOCAL_FILES)
        else:
            shutil.copy2(REPO / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp / "dist"), str(src)],
                   check=True, timeout=600)
    (wheel,) = (tmp / "dist").glob("teleassist-*.whl")
    env = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env)], check=True, timeout=120)
    python = env / "bin" / "python"
    site = Path(subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               check=True, capture_output=True, text=True).stdout.strip())
    deps = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    (site / "zz_dependencies.pth").write_text(_dependencies_pth(deps))
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)],
                   check=True, timeout=300)
    with zipfile.ZipFile(wheel) as archive:
        return env, archive.namelist()


def _dependencies_pth(dirs: set[str]) -> str:
    """A .pth that reaches ``dirs`` and runs their .pth files, except the checkout's editable install (its finder
    would import teleassist and services from the checkout, not from the wheel)."""
    lines = []
    for d in sorted(dirs):
        lines.append(f"import sys; sys.path.append({d!r})\n")
        for pth in sorted(Path(d).glob("*.pth")):
            if pth.name.startswith("__editable__"):
                continue
            for line in pth.read_text().splitlines():
                if line.startswith(("import ", "import\t")):
                    lines.append(line + "\n")
                elif line.strip() and not line.startswith("#"):
                    lines.append(f"import sys; sys.path.append({str(Path(d) / line.strip())!r})\n")
    return "".join(lines)


def _processes_naming(text: str) -> list[int]:
    """PIDs of the processes whose command line holds ``text``."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and text.encode() in (entry / "cmdline").read_bytes():
                pids.append(int(entry.name))
        except OSError:
            continue
    return pids


def _clean_env(tmp: Path) -> dict[str, str]:
    """The environment of a user with no checkout: no PYTHONPATH, no teleassist settings, a fresh home."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH" and not k.startswith("TELEASSIST_")}
    (tmp / "home").mkdir()
    return {**env, "HOME": str(tmp / "home"), "TELEASSIST_DATA_DIR": str(tmp / "data"), "OPENBLAS_NUM_THREADS": "1"}


def test_the_wheel_holds_every_package_and_the_shipped_files(venv: tuple[Path, list[str]]) -> None:
    _, names = venv
    missing = [p for p in _packages() if f"{p.replace('.', '/')}/__init__.py" not in names]
    assert not missing, f"packages missing from the wheel: {missing} (add them to pyproject.toml)"
    assert not sorted(set(_shipped()) - set(names))
    assert not any(n.endswith("active.json") for n in names)
    assert not [n for n in names if n.startswith("services/")], "no top-level services package"


def test_teleassist_up_from_the_wheel_serves_the_shipped_model_and_stops_on_sigint(
    venv: tuple[Path, list[str]], tmp_path: Path
) -> None:
    env_dir, _ = venv
    python, env = env_dir / "bin" / "python", _clean_env(tmp_path)
    where = tmp_path / "cwd"
    where.mkdir()
    imports = subprocess.run(
        [python, "-c", "import importlib, json, sys; print(json.dumps([importlib.import_module(n).__file__ "
         "for n in sys.argv[1:]] + [str(importlib.import_module('teleassist.paths').shipped_models_dir())]))",
         *_packages()], cwd=where, env=env, check=True, capture_output=True, text=True, timeout=300)
    files = json.loads(imports.stdout)
    outside = [f for f in files if not Path(f).is_relative_to(env_dir)]
    assert not outside, f"imported from outside the new environment: {outside}"
    # The fusion's numba kernels compile into a cache keyed by the installed files' paths; warm it as `make` does.
    subprocess.run([python, REPO / "scripts" / "warm_numba_cache.py"], cwd=where, env=env, check=True, timeout=600)
    router_port, api_port = _free_port(), _free_port()
    up = subprocess.Popen(
        [env_dir / "bin" / "teleassist", "up", "--no-console", "--router-port", str(router_port),
         "--api-port", str(api_port)],
        cwd=where, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        lines: list[str] = []
        deadline = time.monotonic() + 180.0
        while time.monotonic() < deadline and up.poll() is None:
            lines.append(up.stdout.readline())
            if "teleassist is up (planar-ndt)" in lines[-1] or "teleassist started" in lines[-1]:
                break
        assert "teleassist is up (planar-ndt): active model planar-ndt v1" in "".join(lines), "".join(lines[-30:])
        token = (tmp_path / "data" / "up" / "api-token").read_text()  # `teleassist up` made it in the data dir
        active = httpx.get(f"http://127.0.0.1:{api_port}/api/v1/robots/default/active-model", timeout=10.0,
                           headers={"Authorization": f"Bearer {token}"}).json()
        assert (active["model_id"], active["version"]) == ("planar-ndt", 1)
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=60.0) == 0, up.stdout.read()[-3000:]
        assert list(where.iterdir()) == []  # nothing written where it ran
        assert (tmp_path / "data" / "models" / "planar-ndt" / "v1.json").is_file()  # the shipped model, installed
        assert not (tmp_path / "home" / ".local" / "share" / "teleassist").exists()  # TELEASSIST_DATA_DIR instead
        deadline = time.monotonic() + 10.0
        while _processes_naming(f"tcp/127.0.0.1:{router_port}") and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _processes_naming(f"tcp/127.0.0.1:{router_port}") == []  # every service stopped with it
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
