"""eqdrive_ros: multi-agent motion forecasting (EqDrive) as a ROS 2 Jazzy package."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("eqdrive_ros")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
