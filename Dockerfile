# viik. Four images from one file (docker-compose.yml builds runtime and planner):
#   runtime (the default target): the service, the core and viik[serve] (no torch, no MuJoCo);
#           the default model ships inside the wheel as package data (viik.shipped_models).
#   gpu:     the same service with onnxruntime-gpu and the CUDA 13 / cuDNN 9 libraries as pip
#           wheels; needs only the host's NVIDIA driver (nvidia-container-toolkit) and
#           VIIK_PROVIDERS=CUDAExecutionProvider,CPUExecutionProvider.
#   trainer: data generation and training (viik[train], CPU torch, Mesa EGL for MuJoCo): the
#           Kubernetes data Job and `torchrun` training (docs/deploy.md).
#   planner: the OMPL planner example with the client SDK, the core, OMPL and MuJoCo (which
#           renders the camera views in the demo), all installed at build time.
# Build: docker build -t viik .        Run: docker run --read-only --tmpfs /tmp -p 127.0.0.1:8000:8000 viik
#        docker build --target gpu -t viik-gpu .  Run: docker run --gpus all ... viik-gpu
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
RUN python -c "from viik.robot import PANDA, sphere_kernels; from viik.collision import CollisionChecker, sdf; sphere_kernels.warm_up(); sdf.warm_up(); CollisionChecker(None).free(PANDA.sample_configurations(200, 0))"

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

FROM build AS gpu-build
# The CPU onnxruntime out, the GPU build in (the same version); its [cuda,cudnn] extras bring
# the CUDA runtime and cuDNN as wheels, which the engine loads with onnxruntime.preload_dlls().
# hadolint ignore=DL3013
RUN pip uninstall -y onnxruntime && pip install 'onnxruntime-gpu[cuda,cudnn]==1.32.0'

FROM ${PYTHON_IMAGE} AS gpu
RUN useradd --create-home --uid 10001 viik
COPY --from=gpu-build /opt/venv /opt/venv
COPY --from=gpu-build --chown=10001 /opt/numba-cache /opt/numba-cache
ENV PATH=/opt/venv/bin:$PATH VIIK_THREADS=2 NUMBA_CACHE_DIR=/opt/numba-cache \
    VIIK_PROVIDERS=CUDAExecutionProvider,CPUExecutionProvider
USER 10001
WORKDIR /app
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/v1/readyz', timeout=2).status == 200 else 1)"]
CMD ["viik", "serve", "--host", "0.0.0.0", "--port", "8000"]

FROM build AS trainer-build
# torch's CPU wheel from its own index (PyPI's Linux torch is a CUDA build of several GB; for
# training on GPUs, name that index instead: .../whl/cu130).
# hadolint ignore=DL3013
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0 && pip install '.[train]'

FROM ${PYTHON_IMAGE} AS trainer
# hadolint ignore=DL3008
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libglx-mesa0 \
        libgles2 libosmesa6 && rm -rf /var/lib/apt/lists/*
RUN useradd --create-home --uid 10001 viik && mkdir /data /runs && chown 10001 /data /runs
COPY --from=trainer-build /opt/venv /opt/venv
COPY --from=trainer-build --chown=10001 /opt/numba-cache /opt/numba-cache
ENV PATH=/opt/venv/bin:$PATH MUJOCO_GL=egl NUMBA_CACHE_DIR=/opt/numba-cache
USER 10001
WORKDIR /app
ENTRYPOINT ["viik"]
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
