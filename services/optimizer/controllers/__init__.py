"""The controllers the optimizer runs, one file each (registered in shared/contracts/controllers.py by name)."""
