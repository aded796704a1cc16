"""Benchmarks that print figures (never timed tests), a module each, run by ``grasp-stabilizer
bench ...`` (:mod:`grasp_stabilizer.lab.bench_cli`):

- ``optimizer``: the stabilizer step on one thread beside its FLOP limit (and on a torch device);
  ``scaling``: the step against hands, horizon and width; ``ticks``: the step ticked as the
  optimizer service ticks it, what both time;
- ``system``: the services launched on loopback for a benchmark, and the measurement of
  stabilized control on a running system (``bench joined``); ``loop`` and ``trial`` (``loop``),
  ``soak`` and ``replay`` run over them;
- ``sim``: the simulated hand alone; ``train``: training at the paper's settings;
- ``common``: a model like a trained one, the sgemm rate and CPU model, writing the JSON.
"""
