"""The bus runtime: the Zenoh session and its typed pub/sub and queryables, the service
skeleton, the router and its access control, health probes and real-time scheduling."""
