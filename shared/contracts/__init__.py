"""The contracts every service and the bus agree on: messages, keys, the wire format and the raw
sensors, units, the config and its defaults, and the controller registry's names and settings.
Light by rule: it imports numpy and pydantic, and nothing of the bus runtime, the model or the
hand side (tests/unit/test_layers.py)."""
