"""Rerun logging of one robot's view: belief, frontiers, graph (nodes coloured by utility,
guidepost nodes enlarged, edges: the graph the robot last decided on), and its goal (a hollow
square of the robot's colour, shown in the world view too) for planners that keep one (an int
``goal`` attribute: a lattice node id, -1 for none). Entity paths ``robots/{i}/...`` on the ``step`` timeline.
The data come as a plain-array frame (``agent.view_frame.robot_frame``), so a recorder process can
log what a simulation process extracted."""

from __future__ import annotations

import numpy as np
import rerun as rr

from agent.view_frame import robot_frame
from world.images import robot_colour
from world.viz import Z_GOAL, Recorder, gray, grid_image, segments

GOAL_HALF_SIZE = 4.0  # cells


def _utility_colours(u: np.ndarray) -> np.ndarray:
    t = np.clip(u / max(float(u.max()), 1.0), 0, 1)[:, None]
    return (np.array([70, 110, 230]) * (1 - t) + np.array([250, 60, 30]) * t).astype(np.uint8)


def log_robot(rec: Recorder, agent, step: int, sim_time_s: float | None = None) -> None:
    log_robot_frame(rec, robot_frame(agent, step, sim_time_s))


def log_robot_frame(rec: Recorder, f: dict) -> None:
    rec.at(f["step"], f["sim_time_s"])
    i = f["robot"]
    base = f"robots/{i}"
    # the belief, its frontiers and the graph's edges only change when a scan added something:
    # they are in the frame then (the viewer shows the latest), keeping a long exploration cheap
    if f["changed"]:
        rec.log(f"{base}/belief", gray(grid_image(f["belief"])))
        fr = f["frontiers"]
        rec.log(f"{base}/frontiers", rr.Points2D(fr[:, ::-1] + 0.5, colors=[(255, 40, 40)], radii=[0.5]))
    pts = f["node_px"]
    radii = np.where(f["guidepost"], 1.6, 0.9)
    radii[f["current"]] = 2.5  # the robot itself
    rec.log(f"{base}/graph/nodes", rr.Points2D(pts, colors=_utility_colours(f["utility"]), radii=radii))
    if f["changed"]:
        a, b = f["edges"]
        rec.log(f"{base}/graph/edges", rr.LineStrips2D(segments(pts[a], pts[b]), colors=[(120, 160, 255)], radii=[0.15]))
    if "goal_px" not in f:
        return  # this planner keeps no goal (it picks the next waypoint each step)
    if f["goal_px"] is not None:
        rec.log(f"{base}/goal", rr.Boxes2D(centers=[f["goal_px"]], half_sizes=[(GOAL_HALF_SIZE, GOAL_HALF_SIZE)],
                                           colors=[robot_colour(i)], radii=rr.Radius.ui_points(2.5),
                                           labels=[f"goal {i}"], show_labels=False, draw_order=Z_GOAL))
    else:
        rec.log(f"{base}/goal", rr.Clear(recursive=False))
