# trackqa service image. Build from the repository root:
#   docker build -f docker/Dockerfile -t trackqa .
# Two stages: the first builds the wheel and exports the locked dependencies with their
# hashes; the second installs exactly those into a venv and carries no source tree.

FROM python:3.11-slim AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 UV_PYTHON_DOWNLOADS=never
COPY tools/uv-requirements.txt /tmp/uv-requirements.txt
RUN pip install --quiet --require-hashes --no-deps -r /tmp/uv-requirements.txt
WORKDIR /src
COPY pyproject.toml uv.lock README.md LICENSE ./
COPY app ./app
COPY frontend ./frontend
COPY migrations ./migrations
COPY vendor ./vendor
COPY docs/examples ./docs/examples
RUN uv build --wheel --out-dir /dist \
 && uv export --frozen --no-dev --no-emit-project --quiet --output-file /dist/requirements.txt

FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# An unprivileged user; "dialout" lets it open serial phantoms passed in with --device.
RUN useradd --system --create-home --home-dir /var/lib/trackqa --shell /usr/sbin/nologin \
        --groups dialout trackqa

COPY --from=build /dist /tmp/dist
COPY docker/install.sh /usr/local/bin/trackqa-install
RUN trackqa-install /opt/trackqa /tmp/dist/requirements.txt /tmp/dist/trackqa-*.whl \
 && rm -rf /tmp/dist
ENV PATH=/opt/trackqa/bin:$PATH

COPY docker/prestart.sh /usr/local/bin/trackqa-prestart
COPY docker/agent-init.sh /usr/local/bin/trackqa-agent-init
COPY docker/agent-start.sh /usr/local/bin/trackqa-agent
RUN chmod 0755 /usr/local/bin/trackqa-prestart /usr/local/bin/trackqa-agent-init \
        /usr/local/bin/trackqa-agent

USER trackqa
WORKDIR /var/lib/trackqa
# Inside a container the service must listen on all interfaces; publish the port on the
# host's loopback only (see compose.yaml) unless a reverse proxy sits in front.
ENV TRACKQA_HOST=0.0.0.0 \
    TRACKQA_PORT=8000 \
    TRACKQA_DATABASE_URL=sqlite:////var/lib/trackqa/trackqa.db
VOLUME ["/var/lib/trackqa"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=4)"

ENTRYPOINT ["trackqa-prestart"]
