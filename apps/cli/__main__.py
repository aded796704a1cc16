"""``python -m grasp_stabilizer.apps.cli``: the command line, as the console script runs it."""

from grasp_stabilizer.apps.cli import main

main()
