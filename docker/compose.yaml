# The API and a separate worker process on one data volume (SQLite in WAL mode is shared
# by the two processes on the same host). Create a token first:
#   docker compose run --rm api token create --scope upload,read,admin
services:
  api:
    build: { context: .., dockerfile: docker/Dockerfile }
    command: ["serve", "--bind", "0.0.0.0:8080", "--workers", "0"]
    # Plain HTTP, published on the host's loopback only: tokens travel in clear, so anything
    # beyond this host reaches the API through a TLS-terminating proxy (Caddy, nginx, a load
    # balancer) in front of it. Publish "8080:8080" only behind such a proxy's network.
    ports: ["127.0.0.1:8080:8080"]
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
