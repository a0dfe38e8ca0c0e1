"""The controller of a tuning file: the one factory of the gateway, simulation and tools."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from immhil.config import MachineParams, MPCParams, ScenarioParams, SOAParams
    from immhil.control.controller import Controller

__all__ = ["build_controller"]


def build_controller(
    name: str,
    machine: MachineParams,
    scenario: ScenarioParams,
    params: MPCParams | SOAParams | None = None,
) -> Controller:
    """A controller from its file in ``configs/controllers`` (by name or path): ``"mpc"``
    (immhil's tuning of the paper's MPC), ``"mpc-paper"`` (Tab. III/IV as printed) or
    ``"soa"`` (the industrial baseline). The file's ``type`` picks the class; ``params``
    (already loaded) replaces the file.

    The scenario and the controller are checked against the machine first
    (:func:`~immhil.config.check_scenario`: the start inside the stroke;
    :func:`~immhil.config.check_controller`: the horizon within the cycle time).

    Raises
    ------
    ConfigError
        The file does not load, or does not fit the machine (it names file, key and value).
    """
    from immhil.config import MPCParams, check_controller, check_scenario, load_controller

    check_scenario(scenario, machine)
    params = params if params is not None else load_controller(name)
    check_controller(params, machine)
    if isinstance(params, MPCParams):
        from immhil.control.mpc import MPCController

        return MPCController(machine, scenario, params)
    from immhil.control.baseline import SOAController

    return SOAController(machine, scenario, params)
