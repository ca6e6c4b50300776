"""Logging set-up shared by every stage: one line per event, on stderr, with the stage's name."""

import logging
import sys

# lines other libraries log at INFO on every call whatever the data: lerobot's dataset constructor resolves a
# video codec even for a dataset with no video feature ("Using video codec: libsvtav1"), which in a stage's log
# reads as if it encoded video. Shown with --verbose.
LIBRARY_NOISE = ("Using video codec:",)


class _LibraryNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if record.name.startswith("flexid") or record.levelno > logging.INFO:
            return True
        message = record.getMessage()
        return not message.startswith(LIBRARY_NOISE)


def setup(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
        force=True,
    )
    if not verbose:
        for handler in logging.getLogger().handlers:
            handler.addFilter(_LibraryNoise())
