"""Contracts shared by every service: units, config, losses and the predictive model's format.

Importing this package is light (numpy and pydantic only); torch is imported only by
``grasp_stabilizer.shared.torch_model``.
"""
