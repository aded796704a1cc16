"""The optimizer service: its node (bus wiring), the controller factory, the prediction tracker."""
