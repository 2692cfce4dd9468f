"""Silence LeRobot's torchcodec probe where it cannot matter: our datasets hold no video.

Every ``LeRobotDataset`` (and ``lerobot-train``'s dataset config) asks which video decoder to use
unless one is given; where torchcodec is installed but FFmpeg's shared libraries are not, the
answer is logged with torchcodec's whole loading traceback before falling back to pyav. Our
datasets store images as PNG, so nothing is decoded either way; only that one message is dropped.
"""

from __future__ import annotations

import logging

PROBE_LOGGER = "lerobot.utils.import_utils"
PROBE_MESSAGE = "'torchcodec' is installed but cannot be loaded"


class _DropTorchcodecProbe(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return PROBE_MESSAGE not in record.getMessage()


def quiet_video_backend_probe() -> None:
    """Drop the probe's message from LeRobot's log (idempotent); every other message stays."""
    log = logging.getLogger(PROBE_LOGGER)
    if not any(isinstance(f, _DropTorchcodecProbe) for f in log.filters):
        log.addFilter(_DropTorchcodecProbe())
