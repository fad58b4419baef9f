# viik, CPU only. Two images from one file (docker-compose.yml builds both):
#   runtime (the default target): the service, the core and viik[serve] (no torch, no MuJoCo);
#           the default model ships inside the wheel as package data (viik.shipped_models).
#   planner: the OMPL planner example with the client SDK, the core, OMPL and MuJoCo (which
#           renders the camera views in the demo), all installed at build time.
# Build: docker build -t viik .        Run: docker run -p 127.0.0.1:8000:8000 viik
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
RUN pip install --upgrade pip==26.3
WORKDIR /src
COPY pyproject.toml README.md ./
COPY viik ./viik
COPY service ./service
COPY export ./export
COPY models ./models
COPY client ./client
# The project and its SDK from this folder; every dependency is pinned (==) in their pyproject.toml.
# hadolint ignore=DL3013
RUN pip install '.[serve]' ./client
# numba compiles viik's sphere kernels and FK once, here, into a cache the runtime user owns.
ENV NUMBA_CACHE_DIR=/opt/numba-cache
RUN python -c "from viik import sphere_kernels; from viik.collision import CollisionChecker; from viik.robot import PANDA; sphere_kernels.warm_up(); CollisionChecker(None).free(PANDA.sample_configurations(200, 0))"

FROM build AS planner-build
# hadolint ignore=DL3013
RUN pip install '.[examples]'

FROM ${PYTHON_IMAGE} AS planner
# Mesa's EGL for MuJoCo's offscreen rendering (the same packages `make` installs). Not pinned:
# Debian's security updates replace these versions, and a pin would break the build.
# hadolint ignore=DL3008
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libglx-mesa0 \
        libgles2 libosmesa6 && rm -rf /var/lib/apt/lists/*
RUN useradd --create-home --uid 10001 viik && mkdir /out && chown 10001 /out
COPY --from=planner-build /opt/venv /opt/venv
COPY --from=planner-build --chown=10001 /opt/numba-cache /opt/numba-cache
COPY examples /app/examples
ENV PATH=/opt/venv/bin:$PATH MUJOCO_GL=egl NUMBA_CACHE_DIR=/opt/numba-cache
USER 10001
WORKDIR /app
# The path JSON and its picture.
VOLUME /out
ENTRYPOINT ["python", "-m", "examples.planner.plan"]
CMD ["--help"]

FROM ${PYTHON_IMAGE} AS runtime
RUN useradd --create-home --uid 10001 viik
COPY --from=build /opt/venv /opt/venv
COPY --from=build --chown=10001 /opt/numba-cache /opt/numba-cache
ENV PATH=/opt/venv/bin:$PATH VIIK_THREADS=2 NUMBA_CACHE_DIR=/opt/numba-cache
USER 10001
WORKDIR /app
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/v1/readyz', timeout=2).status == 200 else 1)"]
CMD ["viik", "serve", "--host", "0.0.0.0", "--port", "8000"]
