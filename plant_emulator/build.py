"""Build the pure models from a scenario's plant configuration."""

from __future__ import annotations

import importlib

import numpy as np

from hil.core.config import DriveModelConfig, PlantConfig
from hil.core.errors import ConfigError, ModelError
from plant_emulator.drive import Drive, IdealTorqueDrive, ServoDrive
from plant_emulator.mechanisms.base import FloatArray, Mechanism
from plant_emulator.motor import ServoMotor
from plant_emulator.plant import CoupledPlant

__all__ = ["MODELS", "build_drive", "build_mechanism", "build_plant", "initial_state"]

#: ``plant.mechanism`` name (:data:`hil.core.config.MECHANISMS`) -> ``"module:Class"`` of its
#: model, imported when a plant is built
MODELS = {
    "shaft": "plant_emulator.mechanisms.shaft:Shaft",
    "gymnast": "plant_emulator.mechanisms.gymnast:Gymnast",
    "excavator": "plant_emulator.mechanisms.excavator:Excavator",
}


def build_mechanism(cfg: PlantConfig) -> Mechanism:
    """The mechanism a scenario names, its class imported only now."""
    module, _, cls = MODELS[cfg.mechanism].partition(":")
    klass = getattr(importlib.import_module(module), cls)
    try:
        return klass(**cfg.mechanism_params)
    except TypeError as err:
        raise ConfigError(f"plant.mechanism_params: {err}") from err
    except ModelError as err:
        raise ConfigError(f"plant.mechanism_params: {err}") from err


def build_drive(cfg: DriveModelConfig) -> Drive:
    try:
        if cfg.kind == "ideal":
            return IdealTorqueDrive(
                torque_limit=cfg.torque_limit,
                encoder_cpr=cfg.encoder_cpr,
                rated_torque=cfg.rated_torque,
            )
        return ServoDrive(
            motor=ServoMotor(**cfg.motor),
            gear_ratio=cfg.gear_ratio,
            current_limit=cfg.current_limit,
            voltage_limit=cfg.voltage_limit,
            rated_current=cfg.rated_current,
            encoder_cpr=cfg.encoder_cpr,
            mapping=cfg.mapping,  # type: ignore[arg-type]
        )
    except ModelError as err:
        raise ConfigError(f"plant.drives: {err}") from err


def build_plant(cfg: PlantConfig) -> CoupledPlant:
    """The coupled plant of a scenario (mechanism + one drive per actuated coordinate)."""
    mech = build_mechanism(cfg)
    return CoupledPlant(mech, [build_drive(d) for d in cfg.drives], max_step=cfg.max_step)


def initial_state(plant: CoupledPlant, cfg: PlantConfig) -> FloatArray:
    """The state the plant is held at until the control starts."""
    n = plant.n
    q0 = plant.mechanism.home if cfg.initial_position is None else np.asarray(cfg.initial_position)
    qd0 = np.zeros(n) if cfg.initial_velocity is None else np.asarray(cfg.initial_velocity)
    for name, v in (("initial_position", q0), ("initial_velocity", qd0)):
        if v.shape != (n,):
            raise ConfigError(
                f"plant.{name} needs {n} values for {cfg.mechanism}, got {v.shape[0]}"
            )
    return plant.initial_state(q0, qd0)
