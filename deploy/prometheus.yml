# Prometheus for deploy/compose.yaml: both service instances' /metrics on the compose
# network (instance is the label of the scraped instance: a or b).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: wncs-edge
    metrics_path: /metrics
    static_configs:
      - targets: ["instance-a:8000"]
        labels: {wncs_instance: a}
      - targets: ["instance-b:8000"]
        labels: {wncs_instance: b}
