# A fleet on one host: a Zenoh router, two server replicas (Zenoh clients of the router), a simulated robot that
# knows only the router, Prometheus scraping every replica, and Grafana with the fleet dashboard provisioned.
#   docker compose -f deploy/compose/docker-compose.yml up --build
# The router listens inside the compose network only (no port published), so it runs without authentication;
# a router other hosts reach needs deploy/zenoh/router.json5's user/password. Grafana: http://127.0.0.1:3000.
name: dpag-fleet
x-replica: &replica
  build: {context: ../.., target: server}
  volumes:
    - ../zenoh/replica.json5:/etc/dpag/replica.json5:ro
  depends_on: [router]
services:
  router:
    build: {context: ../.., target: server}
    command: ["python", "-m", "server.zenoh_router", "--listen", "tcp/0.0.0.0:7447"]
    environment:
      DPAG_ZENOH_ALLOW_UNAUTHENTICATED: "1"
    healthcheck: {disable: true}
  replica-1:
    <<: *replica
    environment:
      DPAG_ZENOH: "1"
      DPAG_ZENOH_CONFIG: /etc/dpag/replica.json5
      DPAG_SERVER_ID: replica-1
  replica-2:
    <<: *replica
    environment:
      DPAG_ZENOH: "1"
      DPAG_ZENOH_CONFIG: /etc/dpag/replica.json5
      DPAG_SERVER_ID: replica-2
  robot:
    build: {context: ../.., target: train}
    command: ["python", "-m", "sim_robot.run", "--transport", "zenoh", "--model", "peg_in_hole", "--failover",
              "--zenoh-connect", "tcp/router:7447", "--task", "peg_in_hole", "--episodes", "1000", "--seed", "3000"]
    environment:
      MUJOCO_GL: egl
    depends_on: [replica-1, replica-2]
  prometheus:
    image: prom/prometheus:v3.1.0
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports: ["127.0.0.1:9090:9090"]
    depends_on: [replica-1, replica-2]
  grafana:
    image: grafana/grafana:11.4.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ../grafana:/var/lib/grafana/dashboards:ro
    ports: ["127.0.0.1:3000:3000"]
    depends_on: [prometheus]
