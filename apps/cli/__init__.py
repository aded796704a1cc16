"""The ``grasp-stabilizer`` command line, by command group:

* :mod:`.services` - ``demo`` (the main job over the services), ``up`` and ``run`` (start
  services), ``monitor-relay`` and ``config``;
* :mod:`.hand` - ``collect``, ``train``, ``stabilize`` (drive a running system) and ``pipeline``
  (the story in one process);
* :mod:`.sim` - ``sim run``, ``sim sweep`` and ``plot-recording``;
* :mod:`.base` - the app, the one error handler every command runs under and :func:`main`;
  :mod:`.common` - the options and helpers the groups share.

The lab's commands (``experiment``, ``report``, ``bench ...``) are a plug-in: the entry point
``lab`` of the group ``grasp_stabilizer.cli`` (the lab's ``cli.register``), loaded here and
skipped if it cannot import. The product never imports the lab.

It works from the robot install (``pip install .``: no torch, mujoco or rerun); a command that
needs an extra says which one to install instead of failing on an import.
"""

# each group's commands register on import, in this order in the help: the services' first (demo)
import grasp_stabilizer.apps.cli.services  # noqa: F401
from grasp_stabilizer.apps.cli import hand, sim  # noqa: F401
from grasp_stabilizer.apps.cli.base import app, load_plugins, main

load_plugins()

__all__ = ["app", "main"]
