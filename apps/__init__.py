"""The programs that compose tagvio's services: the ``tagvio`` CLI, ``up``, demo, experiments, analysis.

The top floor: it may import the core (``tagvio``) and any service (``services.<name>``);
neither of those imports it.
"""
