"""What the two trainers (``imitation``, ``sac``) share: their training maps and their pool of
rollout workers.

Both trainers collect episodes the same way: N copies of a worker class, each holding its own copy
of the policy, get the latest weights, each runs its share of the round's episodes, and the results
come back in one fixed order. Written once here, the two cannot drift apart (how Ray is started,
how jobs are split, in what order results return: the order a run's data is stored and sampled in,
so it decides the run's results as much as its seeds do).
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

if TYPE_CHECKING:
    from world.maps import GridMap


def training_map(maps: str | None, k: int) -> GridMap:
    """Map k of a training set: file ``k mod len`` of the folder ``maps`` (paper PNGs or map_server
    YAMLs, in name order), or generated dungeon k without one; k < 0: generated dungeon -k, the
    held-out evaluation maps (training never draws negative indices)."""
    from world.maps import generate_dungeon, load_map

    if k < 0:
        return generate_dungeon(-k)
    if maps:
        files = _folder_maps(maps)
        return load_map(files[k % len(files)])
    return generate_dungeon(k)


@functools.lru_cache(maxsize=4)
def _folder_maps(folder: str) -> tuple:
    from world.maps import map_files

    return tuple(sorted(map_files(folder), key=lambda p: p.name))  # the order training always used


def init_ray(workers: int, address: str | None) -> bool:
    """Start Ray for ``workers`` one-CPU actors (or join the cluster at ``address``), unless it is
    already running; True when this call started it. No dashboard and no log forwarding: the
    trainer's own progress bars and metrics rows are its output."""
    import ray

    if ray.is_initialized():
        return False
    ray.init(address=address, num_cpus=None if address else workers,
             include_dashboard=False, log_to_driver=False, configure_logging=False)
    return True


class RolloutPool:
    """``workers`` copies of ``worker_cls`` (built from ``cfg_dict``; with ``set_weights(state)``
    and ``collect(jobs, *args) -> list``): Ray actors of one CPU each, or, for ``workers <= 0``,
    one instance in this process and no Ray. A context manager: leaving it ends the actors (and
    Ray, when the pool started it)."""

    def __init__(self, worker_cls: type, cfg_dict: dict, workers: int, address: str | None = None):
        self.remote = workers > 0
        self._started_ray = False
        if not self.remote:
            self.workers: list[Any] = [worker_cls(cfg_dict)]
            return
        import ray

        self._started_ray = init_ray(workers, address)
        actor = ray.remote(num_cpus=1)(worker_cls)
        self.workers = [actor.remote(cfg_dict) for _ in range(workers)]

    def set_weights(self, state: dict) -> None:
        """Every worker holds ``state`` (CPU tensors) when this returns (sent to Ray's object store once)."""
        if not self.remote:
            self.workers[0].set_weights(state)
            return
        import ray

        ref = ray.put(state)
        ray.get([w.set_weights.remote(ref) for w in self.workers])

    def map(self, jobs: list, *args, desc: str | None = None) -> list:
        """``collect``'s results for ``jobs`` (each call also given ``args``). Worker k runs
        ``jobs[k::n]``, and the results come back worker by worker (all of worker 0's, then worker
        1's, ...): not in job order, but the order training always stored its data in. In this
        process: in job order. ``desc`` names a progress bar (per episode in this process, per
        worker with Ray); None shows none."""
        if not self.remote:
            w = self.workers[0]
            if desc is None:
                return w.collect(jobs, *args)
            out = []
            for job in tqdm(jobs, desc=desc, unit="ep", leave=False):
                out += w.collect([job], *args)
            return out
        import ray

        n = len(self.workers)
        futs = [w.collect.remote(jobs[k::n], *args) for k, w in enumerate(self.workers) if jobs[k::n]]
        out = []
        for f in tqdm(futs, desc=desc, unit="worker", leave=False, disable=desc is None):
            out += ray.get(f)
        return out

    def close(self) -> None:
        """End the actors, and Ray when this pool started it (a Ray the caller started stays up)."""
        if not self.remote:
            return
        import ray

        if ray.is_initialized():
            for w in self.workers:
                ray.kill(w)
            if self._started_ray:
                ray.shutdown()
        self.workers, self.remote = [], False

    def __enter__(self) -> RolloutPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
