"""Time node placement (``world.placement.place_nodes``, once per map at world start) on generated
offices of growing size. Compare revisions by running it at each (e.g. in a git worktree).

    python tools/bench_placement.py --sizes 100 200 400 --seed 5
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[100.0, 200.0, 400.0], help="office side lengths (m)")
    ap.add_argument("--seed", type=int, default=5, help="office generator seed")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per size (the best is reported)")
    a = ap.parse_args()
    from world.buildings import generate_office
    from world.lattice import Lattice
    from world.placement import place_nodes

    print("| side (m) | cells | nodes | placement (s, best of %d) |" % a.repeat)
    print("| --- | --- | --- | --- |")
    for size in a.sizes:
        g = generate_office(a.seed, (size, size)).grid()
        plain = Lattice(g.shape, g.cell_size, 4.0)
        place_nodes(g.occupied, g.start_free_cell(), plain, 20.0)  # compiles on the first call
        best, cells = float("inf"), None
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            cells = place_nodes(g.occupied, g.start_free_cell(), plain, 20.0)
            best = min(best, time.perf_counter() - t0)
        print(f"| {size:.0f} | {g.shape[0]} x {g.shape[1]} | {int((cells[:, 0] >= 0).sum())} | {best:.2f} |")


if __name__ == "__main__":
    main()
