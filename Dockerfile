# One image for every service of docker-compose.yml; the entry point is the `hil` tool.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY hil hil
COPY services services
COPY schemas schemas
RUN pip install --no-cache-dir . && mkdir /data
ENTRYPOINT ["hil"]
