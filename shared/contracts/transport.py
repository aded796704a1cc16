"""Transport settings every link of ours shares, in one place: the services' config
(``bus.lease_s``), the Python router and the deployment's router config read them. Light: no
imports (the router loads it without pydantic)."""

#: Zenoh's lease on every link of ours, s (docs/reliability.md, "A cut link, and how soon it is back")
LEASE_S = 3.0
