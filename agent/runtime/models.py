"""A drone's control models from its config: the MPC, the safety filters, the vehicle-model prior
and the ControlStep that runs them. Pure construction, no I/O: the agent, `bench/control.py` and
the tests build the same objects with the same code."""

from __future__ import annotations

import math
from typing import Any

from agent.control.mpc import DistributedMpc, MpcConfig
from agent.control.response import VelocityResponse
from agent.control.safety import LAG_MARGIN_FLOOR_M, SafetyConfig, SafetyFilter, make_safety_filter
from agent.runtime.clock import Clock
from agent.runtime.control_step import ControlStep


def avoid_radius_m(cfg: Any) -> float:
    """The centre distance the MPC plans to keep from every other drone: the safety filter's
    radius at rest (safety distance + its lag margin floor) plus the planning margin."""
    return cfg.safety.safety_distance_m + LAG_MARGIN_FLOOR_M + cfg.traffic.avoid_margin_m


def give_way_band_d_m(safety: Any) -> tuple[float, float]:
    """The down coordinates a drone may climb or sink to while it gives way: the altitude limits
    and the geofence's down range, LAG_MARGIN_FLOOR_M inside them (the filter's position
    barriers act on the lead point, so a hold point on a limit would press against it)."""
    lo_d, hi_d = -safety.max_altitude_m, -safety.min_altitude_m
    if safety.geofence_ned_m is not None:
        lo_d, hi_d = max(lo_d, safety.geofence_ned_m[2][0]), min(hi_d, safety.geofence_ned_m[2][1])
    return lo_d + LAG_MARGIN_FLOOR_M, hi_d - LAG_MARGIN_FLOOR_M


def response_prior(cfg: Any, profile_name: str) -> tuple[VelocityResponse, str]:
    """The starting vehicle model for an autopilot profile: pinned in config, else the profile's."""
    from agent.fc.profiles import profile_named

    profile_model = profile_named(profile_name).velocity_response
    pin = getattr(cfg.response, profile_name, None)
    if pin is not None:
        accel = profile_model.command_accel_m_s2 if pin.command_accel_m_s2 is None else pin.command_accel_m_s2
        return VelocityResponse(pin.tau_xy_s, pin.dead_time_xy_s, pin.tau_z_s, pin.dead_time_z_s, accel), "config"
    return profile_model, f"profile {profile_name}"


def build_mpc(cfg: Any, max_neighbours: int, response: VelocityResponse) -> DistributedMpc:
    """The distributed MPC for a vehicle model, coupled to at most `max_neighbours`."""
    c, s = cfg.control, cfg.safety
    return DistributedMpc(
        MpcConfig(
            horizon_steps=c.horizon_steps,
            dt_s=c.mpc_dt_s,
            max_neighbours=max_neighbours,
            tracking_weight=c.tracking_weight,
            formation_weight_rho=c.formation_weight_rho,
            smoothness_weight=c.smoothness_weight,
            max_speed_xy_m_s=c.max_speed_xy_m_s,
            max_speed_z_m_s=c.max_speed_z_m_s,
            max_accel_m_s2=c.max_accel_m_s2,
            min_altitude_m=s.min_altitude_m,
            max_altitude_m=s.max_altitude_m,
            fc_tau_xy_s=response.tau_xy_s,
            fc_tau_z_s=response.tau_z_s,
            max_iter=c.mpc_max_iter,
            time_limit_s=c.mpc_time_limit_s,
            max_command_accel_m_s2=response.command_accel_m_s2,
            # how long the first command stands before the next solve may change it (ControlStep,
            # "Multi-rate": the ticks between move the sent command towards it, a tick's worth each)
            command_period_s=c.solve_every_ticks / c.rate_hz,
            max_obstacles=cfg.traffic.avoid_max_drones,
            avoid_keep_right_rad=math.radians(cfg.traffic.keep_right_deg),
            avoid_climb_rad=math.radians(cfg.traffic.climb_over_deg),
        )
    )


def build_filter(cfg: Any, response: VelocityResponse) -> SafetyFilter:
    """The safety filter for a vehicle model (its lag margins come from the model's time constants)."""
    c, s = cfg.control, cfg.safety
    return make_safety_filter(
        SafetyConfig(
            safety_distance_m=s.safety_distance_m,
            max_speed_xy_m_s=c.max_speed_xy_m_s,
            max_speed_z_m_s=c.max_speed_z_m_s,
            cbf_rate_1_s=s.cbf_rate_1_s,
            fc_tau_s=response.tau_xy_s,
            fc_tau_z_s=response.tau_z_s,
            neighbour_max_speed_m_s=s.neighbour_max_speed_m_s,
            min_altitude_m=s.min_altitude_m,
            max_altitude_m=s.max_altitude_m,
            geofence_ned_m=s.geofence_ned_m,
            kind=s.filter,
        )
    )


class ModelBuilder:
    """Builds the MPC and a safety filter for a vehicle model (ControlStep rebuilds with it when
    the model changes)."""

    def __init__(self, cfg: Any, max_neighbours: int) -> None:
        self.cfg = cfg
        self.max_neighbours = max_neighbours

    def __call__(self, response: VelocityResponse) -> tuple[DistributedMpc, SafetyFilter]:
        return build_mpc(self.cfg, self.max_neighbours, response), build_filter(self.cfg, response)


def build_control_step(cfg: Any, graph_neighbour_count: int, clock: Clock, prior: VelocityResponse,
                       drone_id: int = 0) -> ControlStep:
    """The drone's ControlStep: MPC, filter and the event-loop side's own fallback filter, for
    the prior vehicle model."""
    c = cfg.control
    models = ModelBuilder(cfg, max(1, graph_neighbour_count))
    mpc, safety = models(prior)
    return ControlStep(
        mpc,
        safety,
        clock,
        horizon_steps=c.horizon_steps,
        dt_s=c.mpc_dt_s,
        max_neighbours=models.max_neighbours,
        consensus_gain=c.consensus_gain,
        max_speed_m_s=c.max_speed_xy_m_s,
        mpc_budget_s=c.stage_budget_s.mpc,
        fallback_safety=build_filter(cfg, prior),
        response=prior,
        models=models,
        command_period_s=1.0 / c.rate_hz,
        max_obstacles=cfg.traffic.avoid_max_drones,
        avoid_radius_m=avoid_radius_m(cfg),
        avoid_age_speed_m_s=cfg.safety.neighbour_max_speed_m_s,
        drone_id=drone_id,
        solve_every_ticks=c.solve_every_ticks,
    )
