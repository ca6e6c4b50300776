"""flexid: a dataset and model-fitting pipeline for flexible and teleoperated manipulators.

Importing the package is cheap on purpose: heavy libraries (torch, lerobot, exudyn) are imported by the
modules that use them, never here.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("flexid")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
