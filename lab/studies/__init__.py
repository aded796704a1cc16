"""The studies that chose the shipped settings, each a script on tuning seeds only
(``python -m grasp_stabilizer.lab.studies.<name> --help``), and ``merge_results``, which merges
single-tool experiment JSONs into a saved ``experiment all`` JSON."""
