# trackqa service image. Build from the repository root:
#   docker build -f docker/Dockerfile -t trackqa .
FROM python:3.12-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/trackqa

# An unprivileged user; "dialout" lets it open serial phantoms passed in with --device.
RUN useradd --system --create-home --home-dir /var/lib/trackqa --shell /usr/sbin/nologin \
        --groups dialout trackqa

# Dependencies first, so that code changes do not reinstall numpy and friends.
COPY pyproject.toml README.md ./
COPY app ./app
# Editable: the service finds migrations/ and frontend/ beside the app package.
RUN pip install -e .

COPY alembic.ini ./
COPY migrations ./migrations
COPY frontend ./frontend
COPY vendor ./vendor
COPY docker/prestart.sh /usr/local/bin/trackqa-prestart
COPY docker/agent-init.sh /usr/local/bin/trackqa-agent-init
COPY docker/agent-start.sh /usr/local/bin/trackqa-agent
RUN chmod 0755 /usr/local/bin/trackqa-prestart /usr/local/bin/trackqa-agent-init \
        /usr/local/bin/trackqa-agent

USER trackqa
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
