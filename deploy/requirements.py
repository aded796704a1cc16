"""Print the requirements of pyproject.toml (base plus the named extras), one per line, so an image
build can install the dependencies in a layer of their own, before the source is copied: a code
change then rebuilds in seconds, not minutes. The ranges stay in pyproject.toml alone.

    python deploy/requirements.py ml viz > requirements.txt
"""

import sys
import tomllib

with open("pyproject.toml", "rb") as f:  # run from the project root
    project = tomllib.load(f)["project"]
reqs = list(project["dependencies"])
for extra in sys.argv[1:]:
    if extra not in project["optional-dependencies"]:
        sys.exit(f"requirements.py: no extra {extra!r} in pyproject.toml")
    reqs += project["optional-dependencies"][extra]
print("\n".join(reqs))
