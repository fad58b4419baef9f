# The service and a planner that takes its goal states from it (examples/planner).
#
#   export VIIK_API_KEY=$(openssl rand -hex 16)    # the key both containers use; keep it to call the service
#   docker compose up --build                      # the planner plans in env-5 and exits
#   docker compose cp planner:/out/. scratch/compose/   # path.json and path.png
#
# The service is published on 127.0.0.1 only; set VIIK_BIND=0.0.0.0 to expose it (the key is
# required either way). Call it from the host with: curl -H "Authorization: Bearer $VIIK_API_KEY" ...
#
# Two replicas behind HAProxy, routed by image key (docs/deploy.md), on port 8080:
#   docker compose --profile replicas up --build viik-1 viik-2 balancer
x-replica: &replica
  image: viik
  build:
    context: .
    target: runtime
  profiles: [replicas]
  read_only: true
  tmpfs: [/tmp]
  environment:
    VIIK_THREADS: "2"
    VIIK_ALLOWED_HOSTS: "localhost,127.0.0.1"
    VIIK_DRAIN_S: "3"
    VIIK_API_KEY: "${VIIK_API_KEY:?set VIIK_API_KEY}"
  stop_grace_period: 20s
services:
  viik:
    build:
      context: .
      target: runtime
    image: viik
    ports: ["${VIIK_BIND:-127.0.0.1}:8000:8000"]
    environment:
      VIIK_THREADS: "2"
      # requests from the host (localhost) and from the planner container (viik)
      VIIK_ALLOWED_HOSTS: "localhost,127.0.0.1,viik"
      VIIK_API_KEY: "${VIIK_API_KEY:?set VIIK_API_KEY, e.g. export VIIK_API_KEY=$(openssl rand -hex 16)}"
    # healthy = GET /v1/readyz is 200 (the image's HEALTHCHECK): the model is loaded and warmed up
  planner:
    build:
      context: .
      target: planner
    image: viik-planner
    depends_on:
      viik:
        condition: service_healthy
    environment:
      VIIK_API_KEY: "${VIIK_API_KEY:?set VIIK_API_KEY}"
    # A batch job, not a server: nothing to probe.
    healthcheck:
      disable: true
    restart: "no"
    # After the image's ENTRYPOINT (python -m examples.planner.plan):
    command: ["--url", "http://viik:8000", "--scene", "env-5", "--out", "/out/path.json", "--picture", "/out/path.png"]
    volumes:
      - planner-out:/out
  viik-1: *replica
  viik-2: *replica
  balancer:
    image: haproxy:2.6
    profiles: [replicas]
    ports: ["${VIIK_BIND:-127.0.0.1}:8080:8000"]
    environment:
      VIIK_LB_BIND: "0.0.0.0:8000"
      VIIK_REPLICA_1: "viik-1:8000"
      VIIK_REPLICA_2: "viik-2:8000"
    volumes:
      - ./deploy/haproxy/haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    depends_on:
      viik-1: {condition: service_healthy}
      viik-2: {condition: service_healthy}
volumes:
  planner-out: {}
