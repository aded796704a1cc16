"""The hand side: the driver protocol every hand (simulated or real) implements, the raw
sensors it reads, and the bridge kit that serves a real hand's driver on the bus."""
