"""ROS 2 for bwexplore: an exploration node for one real robot (``explore``), the world as a ROS 2
simulator (``sim``), and live topics of a run. An optional extra (``pip install -e '.[ros2]'``):
only this package imports rclpy, and only when a ROS 2 command runs."""

from __future__ import annotations

INSTALL_HINT = ("ROS 2 is not installed: pip install -e '.[ros2]' (ROS 2 Kilted's rclpy, Fast DDS and the nav, geometry, "
                "std and visualization messages as wheels)")


class Ros2Missing(RuntimeError):
    """rclpy (or a message package) is not importable; the message says what to install."""


def require_rclpy():
    """rclpy, imported now; a one-line Ros2Missing when the extra is not installed."""
    try:
        import rclpy  # noqa: F401
        from geometry_msgs.msg import PoseStamped  # noqa: F401
        from nav_msgs.msg import OccupancyGrid  # noqa: F401
        from std_msgs.msg import String  # noqa: F401
        from visualization_msgs.msg import MarkerArray  # noqa: F401
    except ImportError as exc:
        raise Ros2Missing(f"{INSTALL_HINT} ({exc.name or exc} is missing)") from None
    return rclpy
