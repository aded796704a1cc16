"""What the services share, in rooms by kind: ``contracts`` (messages, keys, wire, units, config,
the controller registry), ``runtime`` (the bus, the service skeleton, router, ACL, health,
real-time), ``model`` (the predictive model, losses, datasets), ``hand`` (the driver protocol, the
sensors, the bridge kit) and ``monitor`` (the Rerun recording).

Importing this package is light (numpy and pydantic only); torch is imported only by
``grasp_stabilizer.shared.model.torch_model``.
"""
