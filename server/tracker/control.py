"""The tracker's control (pure: no Zenoh, no tracker state): the control laws, the APF call, braking, height.

* :func:`build_control` — what one agent's control needs (:class:`ControlSetup`) from its scenario's typed configs
  (:func:`server.compose.compose`): the TSMC gains (``parameters.controller``), the LiDAR (``parameters.lidar``)
  and the novel LiDAR APF (``parameters.apf``) of a ground robot, the quadrotor model, the body radius and the
  world's SDF;
* :func:`ground_command` — the 2WMR TSMC of SPEC §3.4 (:func:`controllers.sliding_mode.ground_tsmc_complex`)
  towards the desired point ``(px, py, vx, vy, ax, ay[, θ_d, ω_d])`` plus the APF on the latest scan;
* :func:`quad_command` — the fast TSMC of SPEC §3.3 per axis (:func:`controllers.sliding_mode.quad_tsmc`);
* :func:`brake_command` — a follower without fresh neighbours brakes along its heading;
* :func:`height_step` — a quadrotor's commanded height moved towards its target at ``HEIGHT_RATE``.

One robot per call: the arrays are (1, ...) as the vectorised controllers take them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np


__all__ = ["ControlSetup", "build_control", "ground_command", "quad_command", "brake_command", "height_step"]


@dataclass(frozen=True, kw_only=True)
class ControlSetup:
    """One agent's controller, sensing and body (built once from the scenario by :func:`build_control`)."""

    ctrl: Any
    """The TSMC parameters (:func:`controllers.sliding_mode.make_controller` ``("tsmc", ...)``)."""
    is_ground: bool
    """A ground robot (2WMR) rather than a quadrotor."""
    radius: float
    """[m] body radius."""
    sdf: Any
    """The world's signed distance field (clearance)."""
    lidar: Any = None
    """:class:`maps.raycast.LidarSpec` of a ground robot that scans (APF or scan publication), else None."""
    apf: Any = None
    """The novel LiDAR APF (:class:`controllers.apf.LidarApf`, reset for one robot), or None."""
    quad_model: Any = None
    """:class:`controllers.models.QuadrotorModel` of a quadrotor, else None."""


def build_control(scenario, spec, *, avoid: bool, publish_scans: bool | None, formation_kind: str,
                  configs) -> ControlSetup:
    """The control of agent ``spec`` in ``scenario`` (module docstring); ``publish_scans`` None = when the
    formation is supervised and the world has obstacles.  ``configs``: the scenario's typed configs
    (:class:`server.compose.Composed` with ``controller`` (TSMC), ``apf`` (:class:`controllers.apf.ApfParams`) and
    ``lidar`` (:class:`maps.raycast.LidarSpec`)); nothing of the scenario's parameter sections is parsed here."""
    sc, a = scenario, spec
    if getattr(configs, "controller_kind", "tsmc") != "tsmc":
        from ..errors import ConfigError

        raise ConfigError(f"a tracker runs the TSMC; its configs were composed for {configs.controller_kind!r}")
    ctrl = configs.controller
    is_ground = a.is_ground
    radius = float(a.radius)
    sdf = sc.world.sdf(sc.resolution)
    apf = None
    lidar = None
    quad_model = None
    obstacles = sc.has_obstacles  # static or moving (world.moving: the simulated LiDAR sees them)
    scans = publish_scans if publish_scans is not None else (formation_kind == "supervised" and obstacles)
    if is_ground and ((avoid and (obstacles or len(sc.agents) > 1)) or scans):
        from maps.raycast import LidarSpec

        lidar = configs.lidar if configs.lidar is not None else LidarSpec()
    if is_ground and avoid and (obstacles or len(sc.agents) > 1):
        from controllers.apf import make_apf

        apf = make_apf("novel", variant="lidar", world=sc.world, params=configs.apf, body_radius=[radius], lidar=lidar)
        apf.reset(1)
    if not is_ground:
        from controllers.models import QuadrotorModel

        quad_model = QuadrotorModel()
    return ControlSetup(ctrl=ctrl, is_ground=is_ground, radius=radius, sdf=sdf, lidar=lidar, apf=apf,
                        quad_model=quad_model)


def ground_command(t: float, smp, d, ctrl, apf=None, ranges=None) -> tuple[float, float]:
    """``(v, ω)`` of the ground TSMC (``ctrl``: its gains, ``make_controller(...).ground``) towards ``d`` plus the
    APF's correction on ``ranges`` (when ``apf``)."""
    from controllers.sliding_mode import ground_tsmc_complex

    pos = np.array([complex(smp.x, smp.y)])
    h = np.array([complex(math.cos(smp.yaw), math.sin(smp.yaw))])
    pd = np.array([complex(d[0], d[1])])
    vd = np.array([complex(d[2], d[3])])
    ad = np.array([complex(d[4], d[5])])
    hk = {}
    if len(d) > 6:  # a refined (unicycle) plan: its heading θ_d and turn rate ω_d (PlanTrack.sample)
        hk = {"heading_d": np.array([complex(math.cos(d[6]), math.sin(d[6]))]), "omega_d": np.array([d[7]])}
    v, w, _s, _xe = ground_tsmc_complex(pos, h, np.array([smp.v]), pd, vd, ad, ctrl, **hk)
    v, w = float(v[0]), float(w[0])
    if apf is not None:  # the scan is taken by the tracker (every LiDAR period)
        dv, dw = apf(t, np.array([[smp.x, smp.y, smp.yaw]]), np.array([smp.v]), np.array([[d[0], d[1]]]), ranges)
        v += float(dv[0])
        w += float(dw[0])
    return v, w


def quad_command(smp, d, attitude, ctrl, model) -> np.ndarray:
    """(2,) attitude command of the quadrotor TSMC (``ctrl``: ``make_controller(...).quad``) towards ``d``;
    ``attitude``: (pitch, roll) or None (level)."""
    from controllers.sliding_mode import quad_tsmc

    g = model.g
    theta = attitude.reshape(1, 2) if attitude is not None else np.zeros((1, 2))
    ep = np.array([[smp.x - d[0], smp.y - d[1]]])
    ev = np.array([[smp.vx - d[2], smp.vy - d[3]]])
    eth = theta - np.array([[d[4], d[5]]]) / g
    u, _s = quad_tsmc(ep, ev, eth, theta, np.array([1.0]), np.zeros((1, 2)), ctrl, model)
    return u[0]


def brake_command(v: float, brake: float, dt: float) -> tuple[float, float]:
    """``(v', 0)``: the speed ``v`` reduced by ``brake · dt`` towards 0 (no turning)."""
    if v >= 0:
        return max(0.0, v - brake * dt), 0.0
    return min(0.0, v + brake * dt), 0.0


def height_step(z: float, target: float, rate: float, dt: float) -> float:
    """The commanded height ``z`` moved towards ``target`` by at most ``rate · dt``."""
    step = rate * dt
    return z + max(-step, min(step, target - z))
