"""What the fake inverter has seen and done: the counters of its exit summary, logs and tests."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["InverterCounters"]


@dataclass
class InverterCounters:
    """What the fake inverter has seen and done (for logs, tests and the exit summary)."""

    syncs: int = 0
    bad_syncs: int = 0
    """SYNCs of another length than 0x1019 asks for, or with a counter outside 1..0x1019."""
    rpdos: int = 0
    rpdos_ignored: int = 0
    """RPDOs not passed to the delay line: node not OPERATIONAL, PDO off, or the drive not in
    OPERATION_ENABLED (the controlword still acts in the last case)."""
    bad_rpdos: int = 0
    """RPDOs of another length than their mapping (EMCY 0x8210)."""
    late_rpdos: int = 0
    """RPDOs whose setpoint counter (0x2011) is not the last SYNC's: sent for an earlier SYNC,
    they arrived after the next one and are latched a SYNC later than meant (or replaced by
    a newer one before that)."""
    tpdos: int = 0
    tx_errors: int = 0
    sdo_dropped: int = 0
    """SDO requests dropped because the node was STOPPED."""
    malformed_frames: int = 0
    """NMT and SDO frames the service cannot take: NMT of another length than 2, with an
    unknown command or a node id over 127; SDO requests of no byte, too short for a
    multiplexer (dropped), of another length than 8, with an unknown command specifier or a
    segment outside a transfer (answered with abort 0x05040001 where the multiplexer is
    known), and requests canopen's SDO server could not parse."""
    foreign_frames: int = 0
    """Frames on CAN-IDs only the two nodes send (their TPDOs, EMCY, SDO responses, heartbeat
    and boot-up): another node sends on them; ignored."""
    ignored_frames: int = 0
    """Frames for no service of the two nodes: other CAN-IDs, 29-bit ids, error frames,
    remote frames that no TPDO answers."""
    faults: int = 0
    cycles: int = 0
    """Injection cycles started by 0x2200 writes."""
    fault_reaction_steps: int = 0
    """Plant steps taken on the drive's own clock during SYNC-less fault reactions."""
    syncs_paced: int = 0
    """SYNCs that came while it paced (:class:`immhil.rt.SyncPacer`): it expected them."""
    syncs_early: int = 0
    """Of those, SYNCs that came while it slept: earlier than expected, they paid the
    wake-up."""

    @property
    def malformed(self) -> int:
        """All malformed frames ignored (or answered with an SDO abort): bad SYNCs, bad RPDOs
        and the malformed NMT and SDO frames."""
        return self.bad_syncs + self.bad_rpdos + self.malformed_frames
