# The evfleet image: every service (and the Zenoh router) is `evfleet <command>`.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
RUN pip install --no-cache-dir .
# Logs straight to `docker logs`; no .pyc writes into the image at run time.
ENV PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1
ENTRYPOINT ["evfleet"]
CMD ["--help"]
