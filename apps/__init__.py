"""The commands - the CLI, launching the services, the demo, experiments, benchmarks, reports and
plots - apart from the services they drive (``grasp_stabilizer.services``). Apps may import service
cores (the in-process pipeline does); no service imports an app."""
