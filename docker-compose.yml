# Server, lossy-link proxy and client as three containers on one network:
#
#   client --UDP--> netem:9001 --UDP--> server:9000
#
#   docker-compose up --build --exit-code-from client
#
# leaves the client's renders, meshes, progress.jsonl and summary.json in
# ./out/compose and serves its live preview on http://localhost:8080/ (on the
# host's loopback only, unless SGI_PREVIEW_BIND says otherwise) while it
# streams.  The channel and the stream are set from the environment, e.g.
# SGI_LOSS=0.2 SGI_BURST=3 SGI_SEED=7 SGI_BPP=2 docker-compose up ...  The proxy prints
# its measured loss (JSON) every 5 s and when compose stops it.
#
# The profile `dask` encodes a catalog on a Dask cluster of its own: a
# scheduler and two workers (one thread each), and `encode`, which runs
# `sgi encode DIR -o OUTDIR --scheduler tcp://scheduler:8786` over the
# meshes in SGI_CATALOG (default: the bundled Spot) into ./out/catalog:
#
#   docker-compose --profile dask run --rm encode
#
# The workers share no volume with `encode`: each mesh travels to its worker as
# bytes and its .sgi comes back the same way (tools/catalog.py).
version: "3.8"

x-sgi-image: &sgi-image
  build:
    context: .
    dockerfile: Dockerfile
    args:
      BASE_IMAGE: ${SGI_BASE_IMAGE:-python:3.11-slim}
  image: sgi-stream:latest
  networks:
    - sgi

services:
  server:
    <<: *sgi-image
    command:
      - sgi-server
      - --models
      - /app/data
      - --host
      - 0.0.0.0
      - --port
      - "9000"
      - --rate
      - ${SGI_RATE:-2Mbit}
      # 4 bits per top-layer pixel: Spot's SGI keeps its three layers, so the
      # client refines in steps (at the server's default 1 bpp the split
      # search codes only the base layer).
      - --bpp
      - ${SGI_BPP:-4}
    volumes:
      - sgi-cache:/root/.cache/sgi
    # Ready once its UDP port is bound, which it does after encoding every model.
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys; sys.exit(not any(l.split()[1].endswith(':2328') for l in open('/proc/net/udp').readlines()[1:]))"
      interval: 2s
      timeout: 2s
      retries: 300

  netem:
    <<: *sgi-image
    command:
      - sgi-netem
      - --listen
      - 0.0.0.0:9001
      - --upstream
      - server:9000
      - --loss
      - ${SGI_LOSS:-0.05}
      - --burst
      - ${SGI_BURST:-2}
      - --seed
      - ${SGI_SEED:-1}
      - --stats-every
      - 5s
    depends_on:
      - server

  client:
    <<: *sgi-image
    command:
      - sgi-client
      - --server
      - netem:9001
      - --model
      - ${SGI_MODEL:-spot}
      - --out
      - /out
      - --deadline
      - ${SGI_DEADLINE:-30s}
      - --preview-host
      - 0.0.0.0
      - --preview-port
      - "8080"
    # Published on the host's loopback only: SGI_PREVIEW_BIND=0.0.0.0 offers it
    # to the network (the preview has no authentication).
    ports:
      - "${SGI_PREVIEW_BIND:-127.0.0.1}:${SGI_PREVIEW_PORT:-8080}:8080"
    volumes:
      - ./out/compose:/out
    depends_on:
      server:
        condition: service_healthy
      netem:
        condition: service_started

  scheduler:
    <<: *sgi-image
    profiles: ["dask"]
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]

  worker-1: &dask-worker
    <<: *sgi-image
    profiles: ["dask"]
    command:
      - dask
      - worker
      - tcp://scheduler:8786
      - --nthreads
      - "1"
      - --no-dashboard
    volumes:
      - sgi-cache:/root/.cache/sgi
    depends_on:
      - scheduler

  worker-2: *dask-worker

  encode:
    <<: *sgi-image
    profiles: ["dask"]
    command:
      - sgi
      - encode
      - /catalog
      - -o
      - /out
      - --scheduler
      - tcp://scheduler:8786
      - --json
    volumes:
      - ${SGI_CATALOG:-./common/data}:/catalog:ro
      - ./out/catalog:/out
    depends_on:
      - scheduler
      - worker-1
      - worker-2

networks:
  sgi:
    driver: bridge

volumes:
  sgi-cache:
