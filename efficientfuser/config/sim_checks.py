"""The check across config sections that the simulator needs: its views and its step must
agree with the data and control sections the network was trained and is driven with."""

from __future__ import annotations

from efficientfuser.config import Config, ConfigError, SimConfig


def checked_sim_config(cfg: Config) -> SimConfig:
    """The simulator settings of ``cfg`` (its ``sim`` section), checked against the rest: top-down
    views must have the camera's size (``data.camera_size``; the cameras are the rig's), and
    the waypoint interval must be the step of the collected frames."""
    sim = cfg.sim
    if sim.views == "topdown" and tuple(sim.main_size) != tuple(cfg.data.camera_size):
        raise ConfigError(
            f"sim.main_size {list(sim.main_size)} must equal data.camera_size "
            f"{list(cfg.data.camera_size)}: the sim's main view is the camera"
        )
    # The collector saves every control step, so the waypoints (every data.waypoint_stride-th
    # saved frame) are stride steps apart; the tracker turns their spacing into a desired speed
    # with this interval.
    stride = cfg.data.waypoint_stride
    if abs(cfg.control.waypoint_dt - stride * sim.dt) > 1e-9:
        raise ConfigError(
            f"control.waypoint_dt {cfg.control.waypoint_dt} must equal data.waypoint_stride "
            f"{stride} x the sim's step 1 / sim.policy_frequency = {stride * sim.dt:g} s: "
            "the collected waypoints are that far apart"
        )
    return sim
