"""Controller modes (the `mode` column of log.parquet and ControlCommand.mode): the wire
contract's `ControllerMode` (bus/messages.py), under the controller's short name."""

from __future__ import annotations

from driftgate.bus.messages import ControllerMode as Mode

__all__ = ["Mode"]
