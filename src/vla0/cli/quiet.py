"""Silence the known-harmless messages of the libraries vla0 uses, so a working install
does not look broken.

Each filter matches one message exactly enough that anything else still gets through:

- lerobot picks a video decoder every time a dataset is created without one
  (``get_safe_default_video_backend``). Where torchcodec is installed but its FFmpeg
  libraries are missing, each pick logs one warning holding ten tracebacks (one per FFmpeg
  version tried), then falls back to pyav, which is what vla0 decodes with anyway
  (``DataConfig.video_backend``).
- accelerate warns on every checkpoint that it dropped the tied ``lm_head`` weight; it is
  tied again when the model loads.
- Meta-World's scripted experts warn that their gains may exceed the [-1, 1] action clip;
  the environment clips, as intended.

``quiet()`` is called once by the CLI; importing this module does nothing.
"""

from __future__ import annotations

import logging
import warnings


class _DropMatching(logging.Filter):
    def __init__(self, *needles: str):
        super().__init__()
        self.needles = needles

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        return not all(n in text for n in self.needles)


# (logger name, substrings that must all be in the message)
KNOWN_LOG_NOISE = [
    ("lerobot.utils.import_utils", ("torchcodec", "pyav")),
    ("accelerate.utils.other", ("Removed shared tensor", "lm_head")),
]
# (message regex, module regex) of warnings.filterwarnings
KNOWN_WARNINGS = [
    (r"Constant\(s\) may be too high", r"metaworld\.policies"),
]

_done = False


def quiet() -> None:
    """Install the filters (idempotent)."""
    global _done
    if _done:
        return
    for name, needles in KNOWN_LOG_NOISE:
        logging.getLogger(name).addFilter(_DropMatching(*needles))
    for message, module in KNOWN_WARNINGS:
        warnings.filterwarnings("ignore", message=message, module=module)
    _done = True
