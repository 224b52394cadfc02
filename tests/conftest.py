import os

import pytest

os.environ.setdefault("CI", "1")  # keeps Rerun's analytics quiet


def pytest_configure(config) -> None:
    """The test process plans as a bwexplore process does: with one BLAS thread, set once at its
    entry (agent.inference.limit_blas_threads; loading a policy no longer sets it).

    And torch in this process runs one intra-op thread, as the training rollout workers set for
    theirs (RolloutWorker, SACWorker): before, the first in-process worker a test built set it as a
    side effect, so a torch test ran 10-50x slower when it came before that one (its tiny tensors
    spinning two threads on a busy 2-core machine: 25 imitation updates took 58 s, not 4 s)."""
    import torch

    from agent.inference import limit_blas_threads

    limit_blas_threads()
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def dungeon():
    from world.maps import generate_dungeon

    return generate_dungeon(3)


def greedy_team_steps(gmap, n_robots: int, seed: int, steps: int, max_steps: int) -> list[list]:
    """Each robot's observation at each of ``steps`` steps of a greedy team on ``gmap`` (graphs of
    different sizes, for tests of the policy's networks)."""
    from agent.episode import Episode, EpisodeConfig
    from agent.planners.greedy import GreedyPlanner
    from world.world import WorldConfig

    ep = Episode(gmap, lambda i: GreedyPlanner(),
                 EpisodeConfig(n_robots=n_robots, seed=seed, world=WorldConfig(max_steps=max_steps)))
    out = []
    for _ in range(steps):
        ep.step()
        out.append([r.observe() for r in ep.robots])
    return out
