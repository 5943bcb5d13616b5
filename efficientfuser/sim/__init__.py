"""Embedded closed-loop simulator (highway-env) for machines without CARLA.

Modules: ``maps`` (road networks and their junctions), ``classic_maps`` (the first maps),
``town_builder`` (the seeded town generator), ``towns`` (the towns and their splits, every map
by name), ``town_routes`` (a town's routes), ``routes`` (planned lanes, global plan, RoadOption
commands, north/east mapping), ``suites`` (the suites of each split, the training routes and
the table of traffic seeds), ``topdown`` (ego-up top-down views), ``camera`` (the rig's perspective views),
``lights``, ``traffic`` (highway-env's road, vehicles and env, with the traffic), ``monitor``
(infractions and route completion), ``world`` (SimWorld, Observation, run_episode: the one
episode loop), ``drivers`` (the privileged Expert, the baseline, the plan tracker),
``driver_factory`` (a driver by name), ``pool`` (routes on worker processes), ``collect``
(expert drives and takeovers in TCP layout), ``collect_routes`` (many routes' collection on
the pool), ``evaluation`` (a suite driven and scored), ``report`` and ``route_gif`` (the
Markdown report, one route as a GIF), ``commands`` (the collect / interventions / evaluate
commands), ``town_commands`` (``sim towns``, ``sim suites``) and ``look`` (``sim render``).
The settings are ``efficientfuser.config``'s ``sim`` section. Import the modules directly;
this package imports nothing so that ``import efficientfuser.sim`` stays cheap.
"""
