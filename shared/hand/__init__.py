"""The hand side: the driver protocol every hand (simulated or real) implements, and the bridge
kit that serves a real hand's driver on the bus. The raw sensors' format is a contract
(``shared/contracts/sensing.py``)."""
