"""D, success and bytes per robot per step (everything the channel carried: vectors, beacons, headers)
of the learned planner under send policies, on generated maps, in-process, 2 workers.

    python tools/send_policy_bench.py --generate 20 --seed 5000 --robots 4 8 --policies always event:100:16 \
        --message-format q4
"""

from __future__ import annotations

import argparse
import statistics as st
from concurrent.futures import ProcessPoolExecutor


def episode(args):
    gen, n, policy, fmt, ablation = args
    from agent.episode import Episode, EpisodeConfig
    from agent.planners import make_planner
    from world.maps import generate_dungeon, load_map

    gmap = generate_dungeon(gen) if isinstance(gen, int) else load_map(gen)
    seed = gen if isinstance(gen, int) else int(''.join(c for c in gen.split("/")[-1] if c.isdigit()) or 0)
    s = Episode(gmap, lambda i: make_planner("learned", None, ablation, fmt),
                EpisodeConfig(n_robots=n, seed=seed, send_policy=policy)).run()
    return (gen, n, policy, ablation, s["success"], s["distance_max_m"], sum(s["upload_bytes"]) / n / max(1, s["steps"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--generate", type=int, default=20)
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--robots", type=int, nargs="+", default=[4])
    ap.add_argument("--policies", nargs="+", default=["always", "event:100:16"])
    ap.add_argument("--message-format", default="q4")
    ap.add_argument("--zero", action="store_true", help="also the zero-vector ablation (sending always)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--maps", default=None, help="a folder of the paper's map PNGs instead of generated maps")
    ap.add_argument("--count", type=int, default=100, help="with --maps: its first K maps (1.png, 2.png, ...)")
    a = ap.parse_args()
    if a.maps:
        from pathlib import Path

        names = [str(Path(a.maps) / f"{k}.png") for k in range(1, a.count + 1)]
    else:
        names = [a.seed + k for k in range(a.generate)]
    jobs = [(m, n, p, a.message_format, None) for n in a.robots for p in a.policies for m in names]
    if a.zero:
        jobs += [(m, n, "always", a.message_format, "zero") for n in a.robots for m in names]
    from agent.inference import limit_blas_threads

    limit_blas_threads()  # one BLAS thread in this process and the forked workers, as `bwexplore bench`
    with ProcessPoolExecutor(a.workers) as ex:
        rows = list(ex.map(episode, jobs))
    base = {(g, n): d for g, n, p, ab, ok, d, b in rows if p == "always" and ab is None}
    where = f"{a.maps} maps 1-{a.count}" if a.maps else f"{a.generate} generated maps (seeds {a.seed}..{a.seed + a.generate - 1})"
    print(f"{where}, learned {a.message_format}, episode seed = map seed (paper maps: their number)")
    print("| policy | N | success | D (m) | D vs always (paired mean) | bytes / robot / step |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n in a.robots:
        for p in a.policies + (["always+zero"] if a.zero else []):
            pol, ab = ("always", "zero") if p == "always+zero" else (p, None)
            rs = [r for r in rows if r[1] == n and r[2] == pol and r[3] == ab]
            ratio = st.mean(r[5] / base[(r[0], n)] for r in rs) if base else float("nan")
            print(f"| {p} | {n} | {100 * st.mean(r[4] for r in rs):.0f} % | {st.mean(r[5] for r in rs):.1f} | "
                  f"{(ratio - 1) * 100:+.1f} % | {st.mean(r[6] for r in rs):.1f} |")


if __name__ == "__main__":
    main()
