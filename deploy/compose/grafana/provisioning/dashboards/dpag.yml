apiVersion: 1
providers:
  - name: dpag
    type: file
    options:
      path: /var/lib/grafana/dashboards
