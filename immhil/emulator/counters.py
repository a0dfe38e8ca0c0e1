"""What the fake inverter has seen and done: the counters of its exit summary, logs and tests."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["InverterCounters"]


@dataclass
class InverterCounters:
    """What the fake inverter has seen and done (for logs, tests and the exit summary)."""

    syncs: int = 0
    bad_syncs: int = 0
    rpdos: int = 0
    rpdos_ignored: int = 0
    """RPDOs not passed to the delay line: node not OPERATIONAL, PDO off, or the drive not in
    OPERATION_ENABLED (the controlword still acts in the last case)."""
    bad_rpdos: int = 0
    late_rpdos: int = 0
    """RPDOs whose setpoint counter (0x2011) is not the last SYNC's: sent for an earlier SYNC,
    they arrived after the next one and are latched a SYNC later than meant (or replaced by
    a newer one before that)."""
    tpdos: int = 0
    tx_errors: int = 0
    sdo_dropped: int = 0
    """SDO requests dropped because the node was STOPPED."""
    faults: int = 0
    cycles: int = 0
    """Injection cycles started by 0x2200 writes."""
    fault_reaction_steps: int = 0
    """Plant steps taken on the drive's own clock during SYNC-less fault reactions."""
