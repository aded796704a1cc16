"""This release's number, which every message carries beside its schema version.

The release (``major.minor.patch``, the package's version) and a message's schema version
(``<name>/<major>`` with a minor beside it, :mod:`grasp_stabilizer.shared.contracts.codec`) move apart: a
release that changes no message keeps every schema version. The release travels in the envelope
so that a refusal can say which software sent what, and what to upgrade.
"""

from __future__ import annotations

#: The package's version (pyproject.toml says the same; tests/unit/test_contract_versions.py checks).
RELEASE = "0.2.0"
