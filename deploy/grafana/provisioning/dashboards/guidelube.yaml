# Grafana dashboard provider: loads deploy/grafana/dashboards/*.json. Copy to
# /etc/grafana/provisioning/dashboards/ and the dashboards to the path below.
apiVersion: 1
providers:
  - name: guidelube
    folder: guidelube
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards/guidelube
