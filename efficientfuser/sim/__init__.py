"""Embedded closed-loop simulator (highway-env) for machines without CARLA.

Modules: ``config`` (SimConfig), ``maps`` (road networks), ``routes`` (planned lanes, global
plan, RoadOption commands, north/east mapping), ``suites`` (sim-short / sim-long), ``render``
(ego-up views), ``traffic`` (highway-env's road, vehicles and env, with the traffic),
``monitor`` (infractions and route completion), ``world`` (SimWorld, Observation,
run_episode), ``expert`` (privileged Expert, BlindDriver, collect). Import them directly; this
package imports nothing so that ``import efficientfuser.sim`` stays cheap.
"""
