"""The contracts every service and the bus agree on: messages, keys, the wire format, units,
the config and its defaults, and the controller registry's names and settings. Light by rule: it
imports numpy and pydantic, and nothing of the bus runtime (tests/unit/test_structure.py)."""
