"""Embedded closed-loop simulator (highway-env) for machines without CARLA.

Modules: ``maps`` (road networks), ``routes`` (planned lanes, global plan, RoadOption commands,
north/east mapping), ``suites`` (sim-short / sim-long), ``render`` (ego-up views), ``traffic``
(highway-env's road, vehicles and env, with the traffic), ``monitor`` (infractions and route
completion), ``world`` (SimWorld, Observation, run_episode: the one episode loop), ``drivers``
(the privileged Expert, the blind baseline, the plan tracker), ``collect`` (expert drives and
takeovers in TCP layout), ``commands`` (collect / interventions / evaluate on worker
processes), ``report``. The settings are ``efficientfuser.config``'s ``sim`` section. Import
the modules directly; this package imports nothing so that ``import efficientfuser.sim`` stays
cheap.
"""
