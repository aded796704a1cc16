"""The controllers the optimizer runs, one file each (registered in shared/controllers.py by name)."""
