# viik inference service, CPU only: the core and viik[serve] (no torch, no MuJoCo, no
# training or export code paths are needed to serve). The default model ships inside the
# wheel as package data (viik.shipped_models).
# Build: docker build -t viik .        Run: docker run -p 127.0.0.1:8000:8000 viik
ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
RUN pip install --upgrade pip
WORKDIR /src
COPY pyproject.toml README.md ./
COPY viik ./viik
COPY service ./service
COPY export ./export
COPY models ./models
COPY client ./client
RUN pip install '.[serve]' ./client

FROM ${PYTHON_IMAGE} AS runtime
RUN useradd --create-home --uid 10001 viik
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH VIIK_THREADS=2
USER viik
WORKDIR /app
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/v1/readyz', timeout=2).status == 200 else 1)"
CMD ["viik", "serve", "--host", "0.0.0.0", "--port", "8000"]
