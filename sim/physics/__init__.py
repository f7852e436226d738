"""The simulated world of SBv2: its parameters (``params``), the cable kernel (``kernel``), one
DART world with snapshot and restore (``world``), the terrains, the sensors, the waypoint task,
the reality-gap perturbations, and the ``Episode`` that steps them at the control rate
(``episode``); ``worldspec`` describes a world picklably for worker processes."""
