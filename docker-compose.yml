# The service and a planner that takes its goal states from it.
#   docker compose up --build
services:
  viik:
    build: .
    image: viik
    ports: ["8000:8000"]
    environment:
      VIIK_THREADS: "2"
  planner:
    image: viik
    depends_on:
      viik:
        condition: service_healthy
    # ompl is the planner's own dependency, not the service's.
    command: >
      sh -c "pip install --user ompl==2.0.1 &&
             python -m examples.planner.plan --url http://viik:8000 --scene env-3
             --target 0.45 0.1 0.35 0 1 0 0"
    volumes:
      - ./examples:/app/examples:ro
