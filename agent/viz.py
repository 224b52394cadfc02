"""Rerun logging of one robot's view: belief, frontiers, graph (nodes coloured by utility,
guidepost nodes enlarged, edges: the graph the robot last decided on), and its goal (a hollow
square of the robot's colour, shown in the world view too) for planners that keep one (an int
``goal`` attribute: a lattice node id, -1 for none). Entity paths ``robots/{i}/...`` on the ``step`` timeline."""

from __future__ import annotations

import numpy as np
import rerun as rr

from agent.robot import RobotAgent
from world.images import robot_colour
from world.viz import Z_GOAL, Recorder, gray, grid_image

GOAL_HALF_SIZE = 4.0  # cells


def _utility_colours(u: np.ndarray) -> np.ndarray:
    t = np.clip(u / max(float(u.max()), 1.0), 0, 1)[:, None]
    return (np.array([70, 110, 230]) * (1 - t) + np.array([250, 60, 30]) * t).astype(np.uint8)


def log_robot(rec: Recorder, agent: RobotAgent, step: int, sim_time_s: float | None = None) -> None:
    rec.at(step, sim_time_s)
    base = f"robots/{agent.robot}"
    # the belief, its frontiers and the graph's edges only change when a scan added something:
    # log them then (the viewer shows the latest), keeping a long, finished exploration cheap
    changed = agent.belief_changed or step == 0
    if changed:
        rec.log(f"{base}/belief", gray(grid_image(agent.belief.grid)))
        fr = np.argwhere(agent.graph.frontier)
        rec.log(f"{base}/frontiers", rr.Points2D(fr[:, ::-1] + 0.5, colors=[(255, 40, 40)], radii=[0.5]))
    # the graph of the last decision: logging builds nothing of its own (before the first decision,
    # at step 0, the robot's current observation)
    obs = agent.observe()  # the step's one observation (cached: the message and the decision use it too)
    cs = agent.lattice.cell_size
    pts = obs.xy / cs
    guide = obs.features[:, 3] > 0
    radii = np.where(guide, 1.6, 0.9)
    radii[obs.current] = 2.5  # the robot itself
    rec.log(f"{base}/graph/nodes", rr.Points2D(pts, colors=_utility_colours(obs.utility.astype(float)), radii=radii))
    if changed:
        rows, cols = np.nonzero(obs.neighbours[:, 1:] >= 0)
        dst = obs.neighbours[rows, cols + 1]
        keep = rows < dst  # each undirected edge once
        rec.log(f"{base}/graph/edges", rr.LineStrips2D(np.stack([pts[rows[keep]], pts[dst[keep]]], 1),
                                                         colors=[(120, 160, 255)], radii=[0.15]))
    _log_goal(rec, agent, base, cs)


def _log_goal(rec: Recorder, agent: RobotAgent, base: str, cs: float) -> None:
    goal = getattr(agent.planner, "goal", None)
    if not isinstance(goal, (int, np.integer)):
        return  # this planner keeps no goal (it picks the next waypoint each step)
    if 0 <= goal < len(agent.node_xy):
        rec.log(f"{base}/goal", rr.Boxes2D(centers=[agent.node_xy[goal] / cs], half_sizes=[(GOAL_HALF_SIZE, GOAL_HALF_SIZE)],
                                           colors=[robot_colour(agent.robot)], radii=rr.Radius.ui_points(2.5),
                                           labels=[f"goal {agent.robot}"], show_labels=False, draw_order=Z_GOAL))
    else:
        rec.log(f"{base}/goal", rr.Clear(recursive=False))
