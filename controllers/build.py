"""Build a scenario's controller and estimator: shipped laws by name, user laws by module path."""

from __future__ import annotations

import inspect
import re
from typing import Any

import numpy as np

from controllers.base import Controller, PlantInfo, load_controller_class
from controllers.estimator import (
    DesignAcceleration,
    FastKalmanVelocityEstimator,
    FastTorqueInputEstimator,
    KalmanVelocityEstimator,
    TorqueInputEstimator,
    VelocityEstimator,
)
from hil.core.config import ControllerConfig, EstimatorConfig
from hil.core.errors import ConfigError
from plant_emulator.drive import ServoDrive
from plant_emulator.plant import CoupledPlant

__all__ = ["SHIPPED", "build_controller", "build_estimator", "plant_info"]

#: shipped control laws: scenario name -> "module:Class"
SHIPPED = {
    "fuzzy_pid": "controllers.fuzzy_pid:FuzzyPIDController",
    "lqr": "controllers.lqr:LQRController",
}


def plant_info(plant: CoupledPlant) -> PlantInfo:
    """What a controller may know of ``plant`` (all of it readable from real CiA 402 drives)."""
    mech = plant.mechanism
    tpa = np.array(
        [d.gear_ratio * d.motor.K_T if isinstance(d, ServoDrive) else 1.0 for d in plant.drives]
    )
    return PlantInfo(
        joint_names=tuple(mech.joint_names),
        actuated=tuple(mech.actuated),
        torque_limit=np.array([d.peak_joint_torque for d in plant.drives]),
        torque_per_amp=tpa,
    )


def build_controller(
    cfg: ControllerConfig,
    plant: CoupledPlant,
    design_model: CoupledPlant | None = None,
    *,
    info: PlantInfo | None = None,
) -> Controller:
    """Instantiate the scenario's controller.

    ``cfg.cls`` is a shipped name (:data:`SHIPPED`) or ``"package.module:ClassName"``. A class
    whose constructor takes a ``model`` argument receives the design model (the coupled plant the
    scenario describes) for design-time computation (linearisation, tuning). ``info`` is what
    the law may know of the drives (from their objects over the bus); default: derived from
    ``plant`` (offline runs).
    """
    spec = SHIPPED.get(cfg.cls, cfg.cls)
    cls = load_controller_class(spec, where="controller.class", base_dir=cfg.base_dir)
    params: dict[str, Any] = dict(cfg.params)
    sig = inspect.signature(cls.__init__)
    if "model" in sig.parameters and "model" not in params:
        params["model"] = design_model if design_model is not None else plant
    try:
        return cls(info if info is not None else plant_info(plant), **params)
    except TypeError as err:
        raise ConfigError(f"controller.params: {err}") from err
    except ConfigError as err:  # a law names its key under controller.params: the full path
        raise ConfigError(_with_key(str(err))) from err


#: a message that begins with its key(s) under ``controller.params`` (``fuzzy.Ke (=...)``,
#: ``pid.kp, pid.x: unknown``, ``Q needs ...``)
_KEYS_FIRST = re.compile(r"^([A-Za-z_][\w.]*(?:, [A-Za-z_][\w.]*)*)(?= \(=|:| needs | must )")


def _with_key(msg: str) -> str:
    """A law's message with the full dotted key(s): ``controller.params.fuzzy.Ke (=...) ...``
    where it begins with its key(s) (the shipped laws' messages do), else
    ``controller.params: <msg>``."""
    if msg.startswith("controller."):
        return msg
    m = _KEYS_FIRST.match(msg)
    if m is None:
        return f"controller.params: {msg}"
    keys = ", ".join(f"controller.params.{k}" for k in m.group(1).split(", "))
    return keys + msg[m.end() :]


def build_estimator(
    cfg: EstimatorConfig,
    resolution: np.ndarray,
    period: float,
    design: CoupledPlant | None = None,
) -> VelocityEstimator:
    """The scenario's velocity estimator (``cfg.model``, ``cfg.backend``: see
    :mod:`controllers.estimator`). The torque-input model needs ``design``, the design model
    (the controller's own plant model: never the emulated plant's state)."""
    filterpy = cfg.backend == "filterpy"
    if cfg.model == "constant_velocity":
        accel = cfg.accel_std if len(cfg.accel_std) != 1 else cfg.accel_std[0]
        cls = KalmanVelocityEstimator if filterpy else FastKalmanVelocityEstimator
        return cls(resolution, period, accel)
    if design is None:
        raise ConfigError('estimator.model = "torque_input" needs the design model')
    model = DesignAcceleration(design, cfg.model_every)
    bias = cfg.bias_std if len(cfg.bias_std) != 1 else cfg.bias_std[0]
    tcls = TorqueInputEstimator if filterpy else FastTorqueInputEstimator
    return tcls(resolution, period, bias, model)
