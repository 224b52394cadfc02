"""Rerun logging of one robot's view: belief, frontiers (grey: those it presumes team mates saw,
which count for no utility while another frontier is left), graph (nodes coloured by utility,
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
from world.viz import Z_GOAL, Recorder, grid_image, image_format, segments

GOAL_HALF_SIZE = 4.0  # cells
Z_PRESUMED = 30.5  # above the red frontiers (Rerun draws Points2D at 30 by default)


def _utility_colours(u: np.ndarray) -> np.ndarray:
    t = np.clip(u / max(float(u.max()), 1.0), 0, 1)[:, None]
    return (np.array([70, 110, 230]) * (1 - t) + np.array([250, 60, 30]) * t).astype(np.uint8)


def log_robot(rec: Recorder, agent, step: int, sim_time_s: float | None = None) -> None:
    log_robot_frame(rec, robot_frame(agent, step, sim_time_s))


def log_robot_frame(rec: Recorder, f: dict) -> None:
    """A row per entity of robot ``f["robot"]`` (sent as columns by the recorder's ``send``)."""
    rec.at(f["step"], f["sim_time_s"])
    i = f["robot"]
    base = f"robots/{i}"
    # the belief, its frontiers and the graph's edges only change when a scan added something:
    # they are in the frame then (the viewer shows the latest), keeping a long exploration cheap
    pts = f["node_px"]
    if f["changed"]:
        img = grid_image(f["belief"])
        rec.row(f"{base}/belief", rr.Image, buffer=img.tobytes(),
                constant=lambda: rr.Image.from_fields(format=image_format(img, "L")))
        fr = np.argwhere(f["frontier"])
        rec.row(f"{base}/frontiers", rr.Points2D, positions=fr[:, ::-1] + 0.5,
                constant=lambda: rr.Points2D.from_fields(colors=[(255, 40, 40)], radii=[0.5]))
        a, b = f["edges"]
        rec.row(f"{base}/graph/edges", rr.LineStrips2D, strips=segments(pts[a], pts[b]),
                constant=lambda: rr.LineStrips2D.from_fields(colors=[(120, 160, 255)], radii=[0.15]))
    if "frontier_presumed_seen" in f:  # grey, over the red: frontiers team mates presumably saw
        fr = np.argwhere(f["frontier_presumed_seen"])
        rec.row(f"{base}/frontiers_presumed_seen", rr.Points2D, positions=fr[:, ::-1] + 0.5,
                constant=lambda: rr.Points2D.from_fields(colors=[(150, 150, 150)], radii=[0.5], draw_order=Z_PRESUMED))
    radii = np.where(f["guidepost"], 1.6, 0.9)
    radii[f["current"]] = 2.5  # the robot itself
    rec.row(f"{base}/graph/nodes", rr.Points2D, positions=pts, colors=_utility_colours(f["utility"]), radii=radii)
    if "goal_px" not in f:
        return  # this planner keeps no goal (it picks the next waypoint each step)
    goal = np.zeros((0, 2)) if f["goal_px"] is None else np.asarray(f["goal_px"], np.float64).reshape(1, 2)
    # none: an empty row (no box at this step). The half sizes stay in the row: Rerun counts a
    # box batch's boxes by them, so static ones would draw a box at the origin for an empty row
    rec.row(f"{base}/goal", rr.Boxes2D, centers=goal, half_sizes=np.full((len(goal), 2), GOAL_HALF_SIZE),
            constant=lambda: rr.Boxes2D.from_fields(colors=[robot_colour(i)],
                                            radii=rr.Radius.ui_points(2.5), labels=[f"goal {i}"], show_labels=False,
                                            draw_order=Z_GOAL))
