# The service and a planner that takes its goal states from it.
#   VIIK_API_KEY=$(openssl rand -hex 16) docker compose up --build
# The service is published on 127.0.0.1 only; set VIIK_BIND=0.0.0.0 (and a key) to expose it.
services:
  viik:
    build: .
    image: viik
    ports: ["${VIIK_BIND:-127.0.0.1}:8000:8000"]
    environment:
      VIIK_THREADS: "2"
      # requests from the host (localhost) and from the planner container (viik)
      VIIK_ALLOWED_HOSTS: "localhost,127.0.0.1,viik"
      VIIK_API_KEY: "${VIIK_API_KEY:?set VIIK_API_KEY, e.g. VIIK_API_KEY=$(openssl rand -hex 16)}"
  planner:
    image: viik
    depends_on:
      viik:
        condition: service_healthy
    environment:
      VIIK_API_KEY: "${VIIK_API_KEY}"
    # ompl is the planner's own dependency, not the service's.
    command: >
      sh -c "pip install --user ompl==2.0.1 &&
             python -m examples.planner.plan --url http://viik:8000 --scene env-3
             --target 0.45 0.1 0.35 0 1 0 0"
    volumes:
      - ./examples:/app/examples:ro
