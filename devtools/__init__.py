"""The developers' test rigs, run by `make` targets from the repository's root and never shipped
in the wheel: the deployment test on a Docker engine (``deploy_test``), the chaos run
(``chaos``) and the viewer's screenshot in a headless browser (``viewer_shot``)."""
