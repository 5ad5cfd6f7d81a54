"""docker-compose.yml and the Dockerfile: valid, three services, and commands that parse.

``docker-compose config`` validates the file and resolves it, and each
service's command line is then parsed by the program's own argument parser, so
the compose file cannot drift from the CLIs.  The profile ``dask`` (issue 17)
adds a Dask scheduler, two workers and ``encode``, a catalog encode on them;
its commands are parsed by dask's own command-line parsers and ``sgi``'s.
Where a Docker engine runs, ``SGI_COMPOSE_TEST=1`` also builds the image and
runs the three containers (``SGI_BASE_IMAGE`` names the base where Docker Hub is out of reach; see
scripts/docker_base.sh).
"""

from __future__ import annotations

import functools
import importlib
import json
import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
COMPOSE = shutil.which("docker-compose")
PROGRAMS = {
    "sgi-server": "sgi.server.cli",
    "sgi-netem": "sgi.netem.cli",
    "sgi-client": "sgi.client.cli",
    "sgi": "sgi.tools.cli",
}
#: The services of the profile ``dask``, started only with ``--profile dask``.
DASK_PROFILE = {"scheduler", "worker-1", "worker-2", "encode"}

pytestmark = pytest.mark.skipif(COMPOSE is None, reason="docker-compose is not installed")


def compose(*args, env=None):
    clean = {k: v for k, v in os.environ.items() if not k.startswith("SGI_")}
    return subprocess.run(
        [COMPOSE, "-f", "docker-compose.yml", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        env={**clean, **(env or {})},
    )


def resolved(env=None) -> dict:
    """The resolved configuration, read with the YAML parser docker-compose itself runs on."""
    return json.loads(_resolved_json(tuple(sorted((env or {}).items()))))


@functools.cache
def _resolved_json(env: tuple) -> str:
    proc = compose("config", env=dict(env))
    assert proc.returncode == 0, proc.stderr
    interpreter = Path(COMPOSE).read_text(errors="replace").splitlines()[0].removeprefix("#!")
    to_json = "import json, sys, yaml; json.dump(yaml.safe_load(sys.stdin), sys.stdout)"
    try:
        parsed = subprocess.run(
            interpreter.split() + ["-c", to_json],
            input=proc.stdout,
            capture_output=True,
            text=True,
            timeout=60,
        )
    except OSError:
        parsed = None
    if parsed is None or parsed.returncode != 0:
        pytest.skip("no YAML parser next to docker-compose")
    return parsed.stdout


def default_services(config: dict) -> dict:
    """The services ``docker-compose up`` starts without a ``--profile``."""
    return {n: s for n, s in config["services"].items() if not s.get("profiles")}


def option(command: list[str], name: str) -> str:
    return command[command.index(name) + 1]


def published(port) -> dict:
    """A resolved port as a dict: docker-compose 1.x resolves ``IP:PUBLISHED:TARGET`` to
    that string (with ``/tcp``), ``PUBLISHED:TARGET`` to the long form."""
    if isinstance(port, dict):
        return {"host_ip": port.get("host_ip"), **port}
    host_ip, published, target = port.split("/")[0].rsplit(":", 2)
    return {"host_ip": host_ip, "published": int(published), "target": int(target)}


def test_compose_config_is_valid():
    proc = compose("config", "-q")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    # docker-compose 1.x lists every service here, those of a profile too.
    listed = compose("config", "--services").stdout.split()
    assert listed[:3] == ["server", "netem", "client"] and set(listed[3:]) == DASK_PROFILE
    assert compose("config", "--volumes").stdout.split() == ["sgi-cache"]


def test_three_services_from_the_repository_image_on_one_network():
    config = resolved()
    services = default_services(config)
    assert set(services) == {"server", "netem", "client"}
    for name, service in services.items():
        assert Path(service["build"]["context"]) == REPO, name
        assert (REPO / service["build"]["dockerfile"]).is_file()
        assert list(service["networks"]) == ["sgi"], name
        program = service["command"][0]
        assert program == f"sgi-{name}"
    assert config["networks"]["sgi"]["driver"] == "bridge"
    client = services["client"]
    # Renders and summary land in a directory mounted from the host.
    (mount,) = client["volumes"]
    source, target = mount.split(":")[:2]
    assert target == option(client["command"], "--out")
    assert Path(source).is_relative_to(REPO / "out")  # ignored by git
    # The preview is published, and listens on every interface in its container.
    (port,) = map(published, client["ports"])
    assert port["target"] == int(option(client["command"], "--preview-port")) == 8080
    assert option(client["command"], "--preview-host") == "0.0.0.0"
    assert client["depends_on"]["server"]["condition"] == "service_healthy"


def test_the_preview_is_published_on_the_hosts_loopback_unless_asked():
    (port,) = map(published, resolved()["services"]["client"]["ports"])
    assert port["host_ip"] == "127.0.0.1" and int(port["published"]) == 8080
    (port,) = map(
        published, resolved({"SGI_PREVIEW_BIND": "0.0.0.0"})["services"]["client"]["ports"]
    )
    assert port["host_ip"] == "0.0.0.0"


def test_the_services_point_at_each_other():
    services = resolved()["services"]
    server, netem, client = (services[n]["command"] for n in ("server", "netem", "client"))
    assert option(netem, "--upstream") == f"server:{option(server, '--port')}"
    listen_port = option(netem, "--listen").rsplit(":", 1)[1]
    assert option(client, "--server") == f"netem:{listen_port}"
    assert option(server, "--host") == "0.0.0.0"
    # The health check looks for the server's port, in /proc/net/udp's hex.
    check = " ".join(services["server"]["healthcheck"]["test"])
    assert f":{int(option(server, '--port')):04X}'" in check


def test_every_command_line_parses_with_its_programs_own_parser():
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    for name, service in resolved()["services"].items():
        program, *args = service["command"]
        if program == "dask":
            continue  # test_the_dask_profile_commands_parse_with_dasks_own_parsers
        module = PROGRAMS[program]
        assert scripts[program] == f"{module}:main"
        parsed = importlib.import_module(module).build_parser().parse_args(args)
        assert parsed is not None, name


def test_channel_and_stream_come_from_the_environment():
    services = resolved(
        env={"SGI_LOSS": "0.2", "SGI_BURST": "3", "SGI_SEED": "7", "SGI_MODEL": "bunny"}
    )["services"]
    netem, client = services["netem"]["command"], services["client"]["command"]
    assert (option(netem, "--loss"), option(netem, "--burst"), option(netem, "--seed")) == (
        "0.2",
        "3",
        "7",
    )
    assert option(client, "--model") == "bunny"


def test_dockerfile_installs_what_bootstrap_installs():
    dockerfile = (REPO / "Dockerfile").read_text()
    bootstrap = (REPO / "scripts" / "bootstrap.sh").read_text()
    # python:3.11-slim unless the build is given a stand-in (scripts/docker_base.sh).
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11-slim$", dockerfile, re.M)
    assert re.search(r"^FROM \$\{BASE_IMAGE\}$", dockerfile, re.M)
    apt = re.search(r"apt-get install[^\n]*\n([^\n]*)", dockerfile).group(0)
    for package in ("libopenjp2-7", "libosmesa6", "libx11-6", "libgl1", "libglu1-mesa"):
        assert package in apt and package in bootstrap
    # The renderer is a declared dependency (no --no-deps install beside pip's
    # resolver), and both routes end with a clean pip check.
    assert "--no-deps" not in dockerfile and "pyrender==" not in bootstrap
    # The catalog extra: the profile dask's scheduler and workers run the image's dask.
    assert re.search(r'^RUN pip install "\.\[catalog\]" \\\n && pip check$', dockerfile, re.M)
    assert "pip check" in bootstrap
    dependencies = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(d.startswith("arcade-pyrender") for d in dependencies)
    # Every package directory pyproject includes is copied before the install.
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    for folder in setuptools["package-dir"].values():
        assert (REPO / folder).is_dir()
        assert f"COPY {folder}/ {folder}/" in dockerfile
    ignored = (REPO / ".dockerignore").read_text().split()
    assert ".venv" in ignored and ".git" in ignored


def test_the_dask_profile_is_a_scheduler_two_workers_and_an_encode_that_uses_them():
    services = resolved()["services"]
    assert DASK_PROFILE <= set(services)
    for name in DASK_PROFILE:
        service = services[name]
        assert service["profiles"] == ["dask"], name
        assert Path(service["build"]["context"]) == REPO, name
        assert service["image"] == services["server"]["image"], name  # the project's image
        assert list(service["networks"]) == ["sgi"], name
    scheduler = services["scheduler"]["command"]
    assert scheduler[:2] == ["dask", "scheduler"]
    address = f"tcp://scheduler:{option(scheduler, '--port')}"
    for name in ("worker-1", "worker-2"):
        worker = services[name]["command"]
        assert worker[:3] == ["dask", "worker", address], name
        assert option(worker, "--nthreads") == "1"
        assert "scheduler" in services[name]["depends_on"]
    encode = services["encode"]["command"]
    assert encode[:2] == ["sgi", "encode"] and option(encode, "--scheduler") == address
    assert set(services["encode"]["depends_on"]) == {"scheduler", "worker-1", "worker-2"}
    # The catalog is read from a mount, the files land in ./out (ignored by git).
    mounts = dict(m.split(":")[1::-1][:2] for m in services["encode"]["volumes"])
    assert Path(mounts[encode[2]]) == REPO / "common" / "data"  # SGI_CATALOG's default
    assert Path(mounts[option(encode, "-o")]).is_relative_to(REPO / "out")
    mounts = dict(
        m.split(":")[1::-1][:2]
        for m in resolved({"SGI_CATALOG": "/srv/meshes"})["services"]["encode"]["volumes"]
    )
    assert mounts[encode[2]] == "/srv/meshes"


def test_the_dask_profile_commands_parse_with_dasks_own_parsers():
    pytest.importorskip("distributed")
    from distributed.cli.dask_scheduler import main as dask_scheduler
    from distributed.cli.dask_worker import main as dask_worker

    from sgi.tools.cli import build_parser

    services = resolved()["services"]
    _, _, *args = services["scheduler"]["command"]
    assert dask_scheduler.make_context("dask scheduler", args).params["dashboard"] is False
    for name in ("worker-1", "worker-2"):
        _, _, *args = services[name]["command"]
        params = dask_worker.make_context("dask worker", args).params
        assert params["nthreads"] == 1 and params["scheduler"] == "tcp://scheduler:8786"
    _, *args = services["encode"]["command"]
    parsed = build_parser().parse_args(args)
    assert parsed.scheduler == "tcp://scheduler:8786" and parsed.json


def _engine_answers() -> bool:
    docker = shutil.which("docker")
    if docker is None:
        return False
    return subprocess.run([docker, "info"], capture_output=True, timeout=30).returncode == 0


@pytest.mark.skipif(
    os.environ.get("SGI_COMPOSE_TEST") != "1", reason="SGI_COMPOSE_TEST=1 builds and runs images"
)
def test_the_stack_runs_in_containers_at_twenty_percent_loss():
    if not _engine_answers():
        pytest.fail("SGI_COMPOSE_TEST=1 but no Docker engine answers `docker info`")
    out = REPO / "out" / "compose"
    shutil.rmtree(out, ignore_errors=True)
    env = {"SGI_LOSS": "0.2", "SGI_BURST": "2", "SGI_SEED": "3", "SGI_PREVIEW_PORT": "18080"}
    if "SGI_BASE_IMAGE" in os.environ:
        env["SGI_BASE_IMAGE"] = os.environ["SGI_BASE_IMAGE"]
    env["PATH"] = os.environ["PATH"]

    def run(*args, timeout=300):
        return subprocess.run(
            [COMPOSE, "-f", "docker-compose.yml", *args],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=timeout,
            env=env,
        )

    try:
        up = run("up", "--no-color", "--build", "--exit-code-from", "client", timeout=1800)
        proxy_log = run("logs", "--no-color", "netem").stdout  # stopped, not yet removed
    finally:
        run("down")
    assert up.returncode == 0, up.stdout[-3000:] + up.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    # Every layer either recovered or concealed, the end acknowledged or the deadline.
    assert summary["layers_complete"] >= 1
    assert summary["layers_complete"] == summary["layers_total"] or summary["slices_concealed"] > 0
    assert summary["refinements"] >= 1 and (out / summary["final_mesh"]).is_file()
    records = []
    for line in proxy_log.splitlines():
        try:
            records.append(json.loads(line.split("|", 1)[-1]))
        except ValueError:
            pass
    # The proxy, in its own container, dropped what crossed it and said so on exit.
    finals = [r for r in records if isinstance(r, dict) and r.get("event") == "final"]
    assert len(finals) == 1, proxy_log[-2000:]
    final = finals[0]
    assert final["to_client"]["lost"] > 0 and final["to_client"]["forwarded"] > 0
    assert summary["packets_lost"] > 0
