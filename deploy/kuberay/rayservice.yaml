# KubeRay RayService for the policy server: `kubectl apply -f deploy/kuberay/rayservice.yaml` with the KubeRay
# operator installed. serveConfigV2 is deploy/ray_serve.yaml's application; the image is the repo's Dockerfile
# built with the ray extra (pip install '.[ray]'), models mounted at /models, the Zenoh client config at /etc/dpag.
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: dpag-policy-server
spec:
  serveConfigV2: |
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
            DPAG_ZENOH: "1"
            DPAG_ZENOH_CONFIG: /etc/dpag/replica.json5
        deployments:
          - name: PolicyServer
            max_ongoing_requests: 64
            ray_actor_options:
              num_cpus: 2
            autoscaling_config:
              min_replicas: 2
              max_replicas: 16
              target_ongoing_requests: 8
  rayClusterConfig:
    rayVersion: "2.60.0"
    enableInTreeAutoscaling: true
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"  # the head schedules no replica: losing a worker node never takes the controller with it
        dashboard-host: 0.0.0.0
      template:
        spec:
          containers:
            - name: ray-head
              image: dpag-server:ray
              resources:
                limits: {cpu: "2", memory: 4Gi}
                requests: {cpu: "2", memory: 4Gi}
              ports:
                - {containerPort: 6379, name: gcs}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 8000, name: serve}
    workerGroupSpecs:
      - groupName: cpu-replicas
        replicas: 2
        minReplicas: 1
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: dpag-server:ray
                resources:
                  limits: {cpu: "4", memory: 8Gi}
                  requests: {cpu: "4", memory: 8Gi}
                volumeMounts:
                  - {name: models, mountPath: /models, readOnly: true}
                  - {name: zenoh-config, mountPath: /etc/dpag, readOnly: true}
            volumes:
              - name: models
                persistentVolumeClaim: {claimName: dpag-models}
              - name: zenoh-config
                configMap: {name: dpag-zenoh}
