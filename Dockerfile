# One image for the three services of docker-compose.yml (sgi-server,
# sgi-netem, sgi-client); what differs is the command.
# BASE_IMAGE: where Docker Hub is out of reach, scripts/docker_base.sh makes a
# stand-in from Debian's packages (SGI_BASE_IMAGE=sgi-base:bookworm for compose).
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

# libopenjp2-7: JPEG 2000 for glymur; libosmesa6: offscreen OpenGL for pyrender;
# libx11-6, libgl1, libglu1-mesa: pyglet loads them when pyrender imports (its
# viewer), even though nothing opens a window.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        libopenjp2-7 libosmesa6 libx11-6 libgl1 libglu1-mesa \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYOPENGL_PLATFORM=osmesa \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
COPY pyproject.toml README.md ./
COPY common/ common/
COPY server/ server/
COPY client/ client/
COPY netem/ netem/
COPY tools/ tools/
# Every dependency is declared, the renderer included (arcade-pyrender, a
# pyrender fork that accepts a PyOpenGL which can use OSMesa): pip check is clean.
# The catalog extra is Dask, which compose's profile dask runs (issue 17).
RUN pip install ".[catalog]" \
 && pip check
# The bundled model the server serves by default (also installed as package data).
COPY common/data/ data/

CMD ["sgi", "--help"]
