"""The predictive model and what it is measured by: its numpy format and torch twin, the losses
(L_origin, L_eval), datasets and the torch device. torch is imported only by ``torch_model``
(and ``devices``), never by importing this package."""
