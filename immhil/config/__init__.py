"""Configuration files (YAML) -> frozen, validated dataclasses in SI units.

Seven kinds of files live under ``configs/`` (:data:`KINDS`): machines (the plant and its
drive), molds (the load, eq. (3)), scenarios (set-point profiles of one shot), controllers (the
paper's Tab. III and IV, and the SOA baseline), bus (:mod:`immhil.bus.busconfig`), safety
(the gateway's supervision) and faults (fault injection plans). Each is loaded into a tree of
frozen dataclasses whose fields are SI (m, m/s, Pa, m^3, m^3/s, s, rev/s, rev/s^2, N, Nm, kg);
YAML keys carry their unit when it is not SI (``V_th_cm3``, ``p_ref_bar``) and are converted
with the constants of :mod:`immhil.units`.

Modules
-------
schema
    The one generic mechanism: field specs in the dataclass metadata, conversion and checks
    of a YAML mapping, checks of directly built objects, the one strict and bounded reading
    of a YAML file (:func:`read_yaml`: size, aliases expanded, duplicate keys).
files
    The one file lookup of every kind (:func:`resolve_config`, :func:`available_configs`),
    and the files shipped inside the package (docs/design.md section 4).
machine, mold, scenario, controller, safety, faults
    One schema and loader per kind of file.

Every bad input raises :class:`immhil.errors.ConfigError` naming the file, the dotted key path
(``"pump.V_th_cm3"``, ``"conductance[2][0]"``) and the offending value as written in the file.
The names below are imported from the modules, so ``from immhil.config import X`` works for
all of them.
"""

from __future__ import annotations

from immhil.config.controller import (
    CONTROLLER_HELP,
    EstimatorTuning,
    IterationScheme,
    JacobianMode,
    MPCParams,
    MPCTuning,
    SOAMeasurementTuning,
    SOAPackingTuning,
    SOAParams,
    SOAPlannerTuning,
    SOAPressureTuning,
    SOAVelocityTuning,
    VelocityBoundPoint,
    check_controller,
    load_controller,
    max_horizon,
)
from immhil.config.faults import (
    FaultFrames,
    FaultKind,
    FaultPlan,
    FaultSignal,
    FaultSpec,
    load_faults,
)
from immhil.config.files import KINDS, available_configs, resolve_config
from immhil.config.machine import (
    DriveParams,
    HydraulicParams,
    MachineParams,
    PolymerParams,
    PumpParams,
    ReferenceValues,
    ScrewParams,
    SensorParams,
    load_machine,
)
from immhil.config.mold import MoldParams, load_mold
from immhil.config.safety import SafetyParams, load_safety
from immhil.config.scenario import (
    ScenarioParams,
    Switchover,
    SwitchoverKind,
    check_scenario,
    load_scenario,
)
from immhil.config.schema import MAX_YAML_BYTES, MAX_YAML_NODES, read_yaml, yaml_problem

__all__ = [
    "CONTROLLER_HELP",
    "KINDS",
    "MAX_YAML_BYTES",
    "MAX_YAML_NODES",
    "DriveParams",
    "EstimatorTuning",
    "FaultFrames",
    "FaultKind",
    "FaultPlan",
    "FaultSignal",
    "FaultSpec",
    "HydraulicParams",
    "IterationScheme",
    "JacobianMode",
    "MPCParams",
    "MPCTuning",
    "MachineParams",
    "MoldParams",
    "PolymerParams",
    "PumpParams",
    "ReferenceValues",
    "SOAMeasurementTuning",
    "SOAPackingTuning",
    "SOAParams",
    "SOAPlannerTuning",
    "SOAPressureTuning",
    "SOAVelocityTuning",
    "SafetyParams",
    "ScenarioParams",
    "ScrewParams",
    "SensorParams",
    "Switchover",
    "SwitchoverKind",
    "VelocityBoundPoint",
    "available_configs",
    "check_controller",
    "check_scenario",
    "load_controller",
    "load_machine",
    "load_faults",
    "load_mold",
    "load_safety",
    "load_scenario",
    "max_horizon",
    "read_yaml",
    "resolve_config",
    "yaml_problem",
]
