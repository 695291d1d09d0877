# Loads the boards in /var/lib/grafana/dashboards (deploy/grafana/dashboards in the repo).
apiVersion: 1
providers:
  - name: ciql
    folder: ciql
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
