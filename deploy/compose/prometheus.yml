# Every replica's /metrics; each series also carries the replica's server_id (server/metrics.py).
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: dpag
    static_configs:
      - targets: ["replica-1:8000", "replica-2:8000"]
