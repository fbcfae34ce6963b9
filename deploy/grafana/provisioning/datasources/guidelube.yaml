# Grafana data source for the guidelube fleet store (PostgreSQL). Copy to
# /etc/grafana/provisioning/datasources/ and set the host, database and user; the password
# comes from the environment of grafana-server (GUIDELUBE_FLEET_DB_PASSWORD), never from
# this file. Give Grafana a role that can only read (deploy/grafana/readonly.sql).
apiVersion: 1
datasources:
  - name: guidelube fleet store
    uid: guidelube-fleet-store
    type: grafana-postgresql-datasource
    access: proxy
    url: fleet-db.example.net:5432
    user: grafana
    jsonData:
      database: fleet
      sslmode: require
      postgresVersion: 1500
      timescaledb: false
      maxOpenConns: 5
    secureJsonData:
      password: ${GUIDELUBE_FLEET_DB_PASSWORD}
    editable: false
