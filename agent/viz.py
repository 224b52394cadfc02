"""Rerun logging of one robot's view: belief, frontiers, graph (nodes coloured by utility,
guidepost nodes enlarged, edges: the graph the robot last decided on). Entity paths ``robots/{i}/...`` on the ``step`` timeline."""

from __future__ import annotations

import numpy as np
import rerun as rr

from agent.robot import RobotAgent
from world.viz import Recorder, gray, grid_image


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
    obs = agent.last_obs if agent.last_obs is not None else agent.observe()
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
