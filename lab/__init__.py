"""The lab: the study harness that measures the stabilizer against the baselines in simulation
(``experiment``, ``bench``, the results pages), its seed ranges and yardstick, and the study
scripts that chose the shipped settings. An optional extra (``pip install grasp-stabilizer[lab]``);
the product (shared/, services/, apps/) never imports it."""
