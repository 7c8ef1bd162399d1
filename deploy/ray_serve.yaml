# Ray Serve config for the policy server (server/ray_app.py): `serve deploy deploy/ray_serve.yaml` on a running
# cluster whose nodes hold the models at /models and the Zenoh client config at /etc/dpag/replica.json5
# (locally: `DPAG_MODELS_DIR=models serve run server.ray_app:app`). Each replica is the whole `server.app` app
# (routes, batching, metrics, the openpi WebSocket); its onnxruntime threads follow `num_cpus`.
# Sizing (docs/scaling.md): one 2-CPU replica holds about 16 robots at 10 Hz with the DDIM-16 default.
proxy_location: EveryNode
http_options:
  host: 0.0.0.0
  port: 8000
applications:
  - name: dpag
    route_prefix: /
    import_path: server.ray_app:app
    runtime_env:
      env_vars:
        DPAG_MODELS_DIR: /models
        # Zenoh on every replica, as a client of the fleet's routers (docs/scaling.md); "0" for HTTP only
        DPAG_ZENOH: "1"
        DPAG_ZENOH_CONFIG: /etc/dpag/replica.json5
    deployments:
      - name: PolicyServer
        max_ongoing_requests: 64
        ray_actor_options:
          num_cpus: 2
        autoscaling_config:
          min_replicas: 2
          max_replicas: 8
          # a replica batches the requests it holds: 8 ongoing is about half a replica's 16-robot load at 10 Hz
          target_ongoing_requests: 8
          upscale_delay_s: 10
          downscale_delay_s: 120
