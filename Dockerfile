# viik inference service, CPU only. Same steps as `make install` / `make serve`.
# Build: docker build -t viik .        Run: docker run -p 8000:8000 viik
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
# The CPU wheel of torch: PyPI's default torch wheel for Linux carries CUDA (several GB).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
RUN pip install --upgrade pip && pip install --index-url ${TORCH_INDEX_URL} torch==2.13.0
WORKDIR /src
COPY pyproject.toml README.md ./
COPY viik ./viik
COPY service ./service
COPY export ./export
COPY client ./client
RUN pip install . ./client

FROM ${PYTHON_IMAGE} AS runtime
# Debian's Mesa: MuJoCo (imported by pytorch-kinematics) and `viik scenes render` use EGL.
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libglx-mesa0 libgles2 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 viik
COPY --from=build /opt/venv /opt/venv
COPY models /app/models
ENV PATH=/opt/venv/bin:$PATH MUJOCO_GL=egl PYOPENGL_PLATFORM=egl \
    VIIK_MODEL_DIR=/app/models/viik-panda-default VIIK_THREADS=2
USER viik
WORKDIR /app
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status == 200 else 1)"
CMD ["viik", "serve", "--host", "0.0.0.0", "--port", "8000"]
