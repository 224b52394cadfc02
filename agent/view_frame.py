"""What a recording shows of one robot at one step, as plain arrays (no Rerun here).

The simulation process builds these frames and hands them to a recorder process, which turns them
into Rerun archetypes (``agent.viz.log_robot_frame``): encoding stays off the step path, and a
process that only simulates never imports the Rerun SDK. Parts that change only when a scan adds
something (belief, frontiers, graph edges) are included only then; the viewer shows the latest.
"""

from __future__ import annotations

import numpy as np


def robot_frame(agent, step: int, sim_time_s: float | None = None) -> dict:
    """The robot's belief, frontiers, graph of its last decision and goal at ``step``."""
    changed = agent.belief_changed or step == 0
    # the graph the robot last decided on; never the step's cached observation, which logging (right
    # after sensing, before receiving) would build too early and so change the decision
    obs = agent.decided_obs
    if obs is None:  # step 0: no decision yet; an uncached view of its graph now
        obs = agent.graph.observe(agent.robot, agent.step, agent.node, dict(agent.others), visited=agent.visited.copy(),
                                  stood_on=agent.stood_on if agent.presumes_team_sight else None)
    cs = agent.lattice.cell_size
    frame = {"robot": agent.robot, "step": int(step), "sim_time_s": sim_time_s, "changed": bool(changed),
             "node_px": obs.xy / cs, "utility": obs.utility.astype(float), "guidepost": obs.features[:, 3] > 0,
             "current": int(obs.current), "cell_size": cs}
    if changed:
        frame["belief"] = agent.belief.grid.copy()
        frame["frontier"] = agent.graph.frontier.copy()  # the mask: its cells are found by the recorder
        rows, cols = np.nonzero(obs.neighbours[:, 1:] >= 0)
        dst = obs.neighbours[rows, cols + 1]
        keep = rows < dst  # each undirected edge once
        frame["edges"] = (rows[keep], dst[keep])
    if agent.presumes_team_sight:  # every step: hearing team mates grows it without a scan
        frame["frontier_presumed_seen"] = agent.graph.frontier & agent.graph.team_seen
    goal = agent.planner.goal
    if isinstance(goal, (int, np.integer)):  # planners that keep a goal (a lattice node id, -1 for none)
        frame["goal_px"] = agent.node_xy[goal] / cs if 0 <= goal < len(agent.node_xy) else None
    return frame
