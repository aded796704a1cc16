"""The grasp-stabilizer services, one package each: a pure core, a thin node, and ``main()``."""
