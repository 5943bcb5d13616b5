"""The simulator's drivers: the privileged expert, the baseline and the plan tracker.

``Expert`` reads ``Observation.privileged`` (road graph, planned lanes, every vehicle):

* lateral: pure pursuit on the centre line of the planned lanes, the steering angle inverted
  through highway-env's kinematic bicycle (heading rate = v sin(beta) / (L/2));
* speed: cruise speed capped by the curvature ahead (lateral acceleration limit, with the
  distance needed to slow down), IDM car-following behind the vehicle ahead on the route;
* traffic lights: it stops at the route's next stop line on red, and on yellow when it can
  do so gently;
* yielding: every nearby vehicle's next ``horizon`` s is predicted along its own planned
  lanes at constant speed and checked against the ego's "go" profile (accelerate to the target
  speed along the route); at the first predicted overlap the ego stops short of it (at the
  junction's entry when the overlap is inside a junction the ego has not entered yet), unless it
  cannot stop in time and standing still would itself be hit, in which case it goes on.

``BaselineDriver`` is the baseline (constant throttle, no steering: it drives blind);
``PlanTracker`` drives the expert's plan through the policy's waypoint tracker, to measure the
tracker alone. Each driver has ``reset()``, ``set_route(plan)`` and ``step(observation) ->
(throttle, steer, brake)``; ``uses_views = False`` tells
:func:`~efficientfuser.sim.world.run_episode` that it reads no image.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from efficientfuser.config import SimConfig
from efficientfuser.control.pid import WaypointTracker
from efficientfuser.data.features import global_to_ego
from efficientfuser.sim.lights import RED, YELLOW, tail_offset
from efficientfuser.sim.routes import world_to_ne, wrap
from efficientfuser.sim.world import Observation


class Expert:
    """Privileged rule-based driver; ``step(obs) -> (throttle, steer, brake)``."""

    uses_views = False  # reads the privileged state, never the images

    def __init__(self, cfg: SimConfig | None = None) -> None:
        self.cfg = cfg or SimConfig()
        self.p = self.cfg.expert
        self.hint: Optional[int] = None
        self.waiting = False  # True when the last step yielded to a predicted conflict
        self.conflict = None  # the vehicle it yielded to (diagnostics)
        self._shift = max(0, int(round(self.p.time_buffer / self.p.pred_dt)))

    def reset(self) -> None:
        self.hint = None
        self.waiting, self.conflict = False, None

    def set_route(self, route_points) -> None:
        """The global plan is not needed: the expert follows the planned lanes themselves."""

    # -- helpers
    def _ego_state(self, obs: Observation):
        pv = obs.privileged
        if pv is None:
            raise ValueError("Expert needs Observation.privileged")
        ego, path = pv.ego, pv.path
        proj = path.project(ego.position, self.hint)
        self.hint = proj.index
        return pv, ego, path, proj

    def _steer(self, ego, path, s_ego: float) -> float:
        p = self.p
        v = float(ego.speed)
        ld = float(np.clip(p.lookahead_m + p.lookahead_s * v, p.lookahead_min_m, p.lookahead_max_m))
        target = path.point_at(s_ego + ld)
        d = target - ego.position
        h = float(ego.heading)
        fwd = d[0] * math.cos(h) + d[1] * math.sin(h)
        right = -d[0] * math.sin(h) + d[1] * math.cos(h)
        alpha = math.atan2(right, max(fwd, 1e-3))
        kappa = 2.0 * math.sin(alpha) / ld
        sin_beta = float(np.clip(kappa * ego.LENGTH / 2, -0.95, 0.95))
        beta = math.asin(sin_beta)
        delta = math.atan(2.0 * math.tan(beta))
        return float(np.clip(delta / self.cfg.max_steer_rad, -1.0, 1.0))

    def _curve_speed(self, path, s_ego: float, v: float) -> float:
        i0 = path.index_at(s_ego)
        i1 = min(len(path.s) - 1, path.index_at(s_ego + self.p.curve_lookahead_m))
        best = self.p.cruise_speed
        if i1 - i0 < 3:
            return best
        hd = wrap(np.diff(path.heading[i0 : i1 + 1]))
        ds = np.maximum(np.diff(path.s[i0 : i1 + 1]), 1e-6)
        kappa = np.abs(hd) / ds
        kappa = np.convolve(kappa, np.ones(3) / 3, mode="same")
        dist = np.maximum(path.s[i0:i1] - s_ego, 0.0)
        vmax = np.sqrt(self.p.lat_accel / np.maximum(kappa, 1e-4))
        allowed = np.sqrt(vmax**2 + 2 * self.p.comfort_brake * dist)
        return float(min(best, allowed.min()))

    def _predict_other(self, v, road_map, times: np.ndarray, accel: float = 0.0):
        """(T, 2) positions and (T,) headings along the vehicle's own route, at constant speed
        (``accel`` = 0) or speeding up at ``accel`` to its lane's speed limit."""
        lane_index = getattr(v, "target_lane_index", None) or v.lane_index
        route = list(getattr(v, "route", None) or [lane_index])
        keys = [r[:2] for r in route]
        start = keys.index(lane_index[:2]) if lane_index[:2] in keys else None
        chain = [lane_index] + ([(*k, 0) for k in keys[start + 1 :]] if start is not None else [])
        lane = road_map.lane(chain[0])
        s0 = lane.local_coordinates(v.position)[0]
        v0 = float(v.speed)
        if accel > 0:
            vmax = max(v0, float(getattr(lane, "speed_limit", 9.0) or 9.0))
            t_cap = (vmax - v0) / accel
            tt = np.minimum(times, t_cap)
            ds = v0 * tt + 0.5 * accel * tt**2 + vmax * (times - tt)
        else:
            ds = v0 * times
        pos = np.empty((len(times), 2))
        head = np.empty(len(times))
        for k in range(len(times)):
            s = s0 + ds[k]
            j = 0
            ln = lane
            while s > ln.length and j + 1 < len(chain):
                s -= ln.length
                j += 1
                ln = road_map.lane(chain[j])
            pos[k] = ln.position(s, 0.0)
            head[k] = ln.heading_at(s)
        return pos, head

    def _overlap_buffered(self, pe, he, po, ho, L, W) -> np.ndarray:
        """Overlap at each ego time step with the other car anywhere within +-time_buffer."""
        n = len(pe)
        shifts = range(-self._shift, self._shift + 1, max(1, self._shift // 2))
        out = np.zeros(n, dtype=bool)
        idx = np.arange(n)
        for k in shifts:
            j = np.clip(idx + k, 0, n - 1)
            out |= self._overlap(pe, he, po[j], ho[j], L, W)
        return out

    def _go_profile(self, path, s_ego: float, v0: float, v_target: float, times: np.ndarray):
        a = self.p.go_accel
        v = np.minimum(v0 + a * times, max(v_target, v0)) if v0 <= v_target else np.full_like(times, v0)
        ds = np.concatenate([[v[0] * times[0]], (v[1:] + v[:-1]) / 2 * np.diff(times)])
        s = s_ego + np.cumsum(ds)
        idx = np.clip(np.searchsorted(path.s, s), 0, len(path.s) - 1)
        return s, path.xy[idx], path.heading[idx]

    def _overlap(self, pe, he, po, ho, L, W) -> np.ndarray:
        d = po - pe
        c, s = np.cos(he), np.sin(he)
        d_long = d[:, 0] * c + d[:, 1] * s
        d_lat = -d[:, 0] * s + d[:, 1] * c
        dh = ho - he
        ext_long = L / 2 * np.abs(np.cos(dh)) + W / 2 * np.abs(np.sin(dh))
        ext_lat = L / 2 * np.abs(np.sin(dh)) + W / 2 * np.abs(np.cos(dh))
        return (np.abs(d_long) < L / 2 + ext_long + self.p.margin_long) & (
            np.abs(d_lat) < W / 2 + ext_lat + self.p.margin_lat
        )

    def _junction_entry_before(self, path, road_map, s_c: float, s_ego: float) -> Optional[float]:
        """s of the entry of the junction holding s_c, if the ego has not entered it yet."""
        i = path.index_at(s_c)
        lane_pos = int(path.lane_id[i])
        if path.lanes[lane_pos][:2] not in road_map.junction_of:
            return None
        j = lane_pos
        while j > 0 and path.lanes[j - 1][:2] in road_map.junction_of:
            j -= 1
        entry_idx = int(np.argmax(path.lane_id == j))
        s_entry = float(path.s[entry_idx])
        return s_entry if s_entry > s_ego + 0.5 else None

    # -- the policy
    def step(self, obs: Observation):
        pv, ego, path, proj = self._ego_state(obs)
        p = self.p
        s_ego, v = proj.s, float(ego.speed)
        steer = self._steer(ego, path, s_ego)
        v_target = self._curve_speed(path, s_ego, v)
        remaining = path.length - s_ego
        accel = p.speed_gain * (v_target - v)
        times = np.arange(p.pred_dt, p.horizon + 1e-9, p.pred_dt)
        s_go, pe, he = self._go_profile(path, s_ego, v, v_target, times)
        lead, first_conflict = self._scan(pv, ego, path, proj, times, pe, he)
        if lead is not None:
            accel = min(accel, self._follow(v, v_target, *lead))
        self.waiting, self.conflict = False, None
        if first_conflict is not None:
            accel = self._yield(accel, first_conflict, pv, ego, path, s_ego, v, s_go, times)
        accel = self._obey_lights(accel, pv, path, s_ego, v, obs.timestamp, ego.LENGTH)
        if remaining < p.arrive_m:
            accel = min(accel, 0.0)
        throttle = float(np.clip(accel / self.cfg.max_accel, 0.0, 1.0))
        brake = float(np.clip(-accel / self.cfg.max_brake, 0.0, 1.0))
        if v < p.hold_speed and accel < 0:
            brake = max(brake, p.hold_brake)
        return throttle, steer, brake

    def _scan(self, pv, ego, path, proj, times, pe, he):
        """The nearest car ahead on the route, as (gap m, speed m/s), and the first predicted
        conflict with another car, as (time index, car, its positions, its headings); each
        None when there is none."""
        p = self.p
        L, W = ego.LENGTH, ego.WIDTH
        s_ego, i0 = proj.s, proj.index
        first_conflict = None
        lead_gap, lead_speed = None, 0.0
        for other in pv.road.vehicles:
            if other is ego:
                continue
            rel = other.position - ego.position
            if float(np.hypot(*rel)) > p.consider_radius:
                continue
            # where is it relative to the route?
            po_proj = path.project(other.position, i0, window=(-12, 70))
            on_route = abs(po_proj.lateral) < p.on_route_lateral and abs(
                float(wrap(other.heading - path.heading[po_proj.index]))
            ) < np.radians(p.on_route_heading_deg)
            if on_route and po_proj.s <= s_ego:
                continue  # a follower: its job to keep away
            if on_route and po_proj.s > s_ego:
                gap = po_proj.s - s_ego - L
                if lead_gap is None or gap < lead_gap:
                    lead_gap, lead_speed = gap, float(other.speed)
                continue
            if getattr(other, "light_stop", False):
                continue  # it stops at its light, short of the junction
            po, ho = self._predict_other(other, pv.road_map, times)
            mask = self._overlap_buffered(pe, he, po, ho, L, W)
            if other.speed < p.other_slow:  # it may also speed up
                pa, ha = self._predict_other(other, pv.road_map, times, accel=p.other_accel)
                mask |= self._overlap_buffered(pe, he, pa, ha, L, W)
            hit = np.nonzero(mask)[0]
            if len(hit) and (first_conflict is None or hit[0] < first_conflict[0]):
                first_conflict = (int(hit[0]), other, po, ho)
        return (None if lead_gap is None else (lead_gap, lead_speed)), first_conflict

    def _follow(self, v: float, v_target: float, gap: float, lead_speed: float) -> float:
        """IDM's acceleration behind a leader ``gap`` m ahead driving at ``lead_speed``."""
        p = self.p
        dv = v - lead_speed
        s_star = p.follow_gap + max(0.0, v * p.follow_time + v * dv / (2 * math.sqrt(p.idm_decel * p.idm_accel)))
        return p.idm_accel * (1 - (v / max(v_target, p.idm_min_speed)) ** 4 - (s_star / max(gap, p.idm_min_gap)) ** 2)

    def _stop_within(self, accel: float, room: float, v: float) -> float:
        """``accel`` capped to stop in ``room`` m from ``v`` m/s: the approach speed for that
        room at the comfortable deceleration, no acceleration in the last metres, and harder
        braking when the room needs more than comfortable."""
        p = self.p
        need = v * v / (2 * max(room, 0.05))
        v_ok = math.sqrt(2 * p.comfort_brake * max(room - p.stop_slack_m, 0.0))
        accel = min(accel, p.approach_gain * (v_ok - v), 0.0 if room < p.creep_room_m else accel)
        if need > p.comfort_brake:
            accel = min(accel, -need * p.hard_brake_margin)
        return accel

    def _clear_of_stop_line(self, path, s_stop: float, s_ego: float, length: float, s_limit: float) -> float:
        """``s_stop`` moved on until the tail is ``sim.expert.stop_line_clear_m`` over a stop
        line the nose has crossed (a car that waits astride the line runs the red when it goes
        on), if that stays short of ``s_limit``."""
        for s_line, _stop in path.stop_lines:
            clear = s_line + tail_offset(length) + self.p.stop_line_clear_m
            if s_ego + length / 2 > s_line and s_ego < clear and s_stop < clear <= s_limit:
                return clear
        return s_stop

    def _obey_lights(self, accel: float, pv, path, s_ego: float, v: float, t: float, length: float) -> float:
        """Stop at the route's next stop line when its light is red, or yellow and the stop
        needs at most ``sim.expert.yellow_brake``; go on through a yellow it cannot stop for
        and past a line its nose has crossed. Sets ``waiting`` when it stops."""
        p = self.p
        if pv.signals is None:
            return accel
        for s_line, stop in path.stop_lines:
            gap = s_line - s_ego - length / 2  # nose to line
            if gap < -p.light_stop_m:
                continue  # crossed: clear the line
            if gap > p.light_lookahead_m:
                break
            state = pv.signals.state(stop, t)
            room = gap - p.light_stop_m
            need = v * v / (2 * max(room, 0.05))
            if state == RED or (state == YELLOW and need <= p.yellow_brake):
                self.waiting = True
                return min(self._stop_within(accel, room, v), 0.0 if room <= 0 else accel)
            break
        return accel

    def _yield(self, accel: float, conflict, pv, ego, path, s_ego: float, v: float, s_go, times) -> float:
        """Stop short of the first conflict (at the junction's entry when it lies inside a
        junction not yet entered); when that is too late, stop only if standing still is safe
        from the other car, else go on. Sets ``waiting`` and ``conflict`` when it yields."""
        p = self.p
        L, W = ego.LENGTH, ego.WIDTH
        k, other, po, ho = conflict
        s_c = float(s_go[k])
        s_stop = s_c - L - p.stop_buffer
        entry = self._junction_entry_before(path, pv.road_map, s_c, s_ego)
        if entry is not None:
            s_stop = min(s_stop, entry - p.junction_stop_m)
        s_stop = self._clear_of_stop_line(path, s_stop, s_ego, L, s_c - L)
        room = s_stop - s_ego
        need = v * v / (2 * max(room, 0.05))
        if room > p.stop_room_min and need <= self.cfg.max_brake * p.brake_reserve:
            self.waiting, self.conflict = True, other
            return self._stop_within(accel, room, v)
        # too late to stop short: stop only if standing here is safe from it
        still = self._overlap(
            np.repeat(ego.position[None], len(times), 0), np.full(len(times), ego.heading), po, ho, L, W
        )
        if not still.any():
            self.waiting, self.conflict = True, other
            return min(accel, -self.cfg.max_brake)
        return max(accel, self.cfg.max_accel)


class BaselineDriver:
    """The baseline: constant throttle, zero steering, no brake (it reads nothing)."""

    uses_views = False

    def __init__(self, throttle: float = 0.5) -> None:
        self.throttle = float(throttle)

    def reset(self) -> None:
        pass

    def set_route(self, route_points) -> None:
        pass

    def step(self, obs):
        return self.throttle, 0.0, 0.0


class PlanTracker:
    """The expert's plan driven through the policy's waypoint tracker: the expert's acceleration
    of this step, laid along the planned lanes as ``num_waypoints`` waypoints ``waypoint_dt``
    apart (what a perfect network would predict), steered and throttled by
    :class:`~efficientfuser.control.pid.WaypointTracker` with ``control``. It measures the
    tracker alone, and so the tracker's gains."""

    uses_views = False

    def __init__(self, cfg: SimConfig, control, num_waypoints: int = 4) -> None:
        self.cfg, self.control, self.n = cfg, control, int(num_waypoints)
        self.expert = Expert(cfg)
        self.tracker = WaypointTracker(control)

    def reset(self) -> None:
        self.expert.reset()
        self.tracker.reset()

    def set_route(self, route_points) -> None:
        pass

    def step(self, obs):
        throttle, _, brake = self.expert.step(obs)
        pv = obs.privileged
        s = pv.path.project(pv.ego.position, self.expert.hint).s
        accel = throttle * self.cfg.max_accel - brake * self.cfg.max_brake
        v, dt, along = float(obs.speed), self.control.waypoint_dt, []
        for _ in range(self.n):
            v_next = max(0.0, v + accel * dt)
            s += 0.5 * (v + v_next) * dt
            v = v_next
            along.append(pv.path.point_at(s))
        ego = np.asarray(obs.position, dtype=float)
        waypoints = global_to_ego(world_to_ne(np.array(along)), ego, obs.compass)
        target = global_to_ego(np.asarray(obs.target_point, dtype=float), ego, obs.compass)
        throttle, steer, brake, _ = self.tracker.step(waypoints, obs.speed, target)
        return throttle, steer, brake
