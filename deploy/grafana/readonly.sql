-- A read-only role for Grafana on the fleet store (run as the store's owner, in its
-- database). The recorders own the tables; Grafana only reads them, partitions made
-- later included.
CREATE ROLE grafana LOGIN PASSWORD :'password';
GRANT USAGE ON SCHEMA public TO grafana;
GRANT SELECT ON ALL TABLES IN SCHEMA public TO grafana;
ALTER DEFAULT PRIVILEGES IN SCHEMA public GRANT SELECT ON TABLES TO grafana;
