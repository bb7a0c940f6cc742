# The API and a separate worker process on one data volume (SQLite in WAL mode is shared
# by the two processes on the same host). Create a token first:
#   docker compose run --rm api token create --scope upload,read,admin
services:
  api:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["serve", "--bind", "0.0.0.0:8080", "--workers", "0"]
    ports: ["8080:8080"]
    volumes: ["terrasense-data:/var/lib/terrasense/data"]
    restart: unless-stopped
  worker:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["worker", "--workers", "1"]
    volumes: ["terrasense-data:/var/lib/terrasense/data"]
    depends_on: [api]
    restart: unless-stopped
volumes:
  terrasense-data: {}
