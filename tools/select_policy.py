"""Model selection (not a test): policies compared on the same held-out generated maps, paired.

    python tools/select_policy.py --checkpoints agent/checkpoints/learned.pt runs/train3/policies/iter_*.pt \
        [--generate 50] [--seed 5000 [6000 ...]] [--robots 4 8] [--workers 2] [--out runs/select] [--ablation]

Each checkpoint runs ``bwexplore bench --planners learned --checkpoint P`` on the same maps and
seeds (records keyed by the checkpoint's content hash, so a rerun reuses finished episodes and a
retrained file is measured again). The table gives, per team size, success, D's mean with the t
95 % interval of the mean, and D's mean paired difference from the first checkpoint (the
reference) with its own interval: on the same maps, the paired interval is far tighter than the two
means' intervals suggest; select.md, select.csv and select.png (D per policy) go to --out.
``--ablation`` adds each policy with ``--message-ablation zero``, its
change (positive: zeroing the vectors makes D longer, the messages carry what it uses) and that
gap minus the first policy's on the same maps.
Several ``--seed`` values pool map sets (``--generate`` maps from each; the sets must not overlap).
Relative changes (the D ratio against the first policy, the zero-vector gap) are ratios of means
minus 1 (what the issue's criteria compare), with a bootstrap 95 % interval over maps (5000 draws,
seeded, maps resampled with both of their episodes so the pairing stays).
Use seeds that neither training (generated 8000+ for its evaluation) nor the test bench (9000) use.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from pathlib import Path

import numpy as np


def run_bench(ck: Path, out: Path, a, seed: int, ablation: bool) -> dict[tuple[str, int], dict]:
    where = ["--maps", str(seed)] if a.maps else ["--generate", str(a.generate), "--seed", str(seed)]
    cmd = [sys.executable, "-m", "launch.cli", "bench", *where,
           "--robots", *map(str, a.robots), "--planners", "learned", "--checkpoint", str(ck), "--workers",
           str(a.workers), "--out", str(out), "--no-oracle"] + (["--message-ablation", "zero"] if ablation else [])
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    rows = list(csv.DictReader(open(out / "episodes.csv")))
    return {(r["map"], int(r["robots"])): r for r in rows if r["planner"] == "learned"}


from launch.stats import interval  # noqa: E402  (the one interval method)


BOOTSTRAP_DRAWS = 5000
# generated-map seeds with another use: training's evaluation episodes (ImitationTrainer.evaluate,
# 6 maps by default) and the test maps the bench and the model card's 300-map runs use
RESERVED_MAPS = ((8000, 8100, "training's evaluation maps"), (9000, 9300, "the test maps"))


def _bootstrap(stat, *columns: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """stat(*column means) in %, with a bootstrap 95 % interval: maps resampled (seeded) with every
    column's value for that map, so the pairing stays."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(columns[0]), size=(BOOTSTRAP_DRAWS, len(columns[0])))
    draws = stat(*(c[idx].mean(1) for c in columns))
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return float(stat(*(c.mean() for c in columns))) * 100, float(lo) * 100, float(hi) * 100


def ratio_interval(num: np.ndarray, den: np.ndarray) -> tuple[float, float, float]:
    """mean(num) / mean(den) - 1 in %, with a bootstrap 95 % interval over the paired maps."""
    return _bootstrap(lambda n, d: n / d - 1, num, den)


def gap_difference(z: np.ndarray, d: np.ndarray, z0: np.ndarray, d0: np.ndarray) -> tuple[float, float, float]:
    """A policy's zero-vector gap minus the reference's (points of %), on the same maps, with a
    bootstrap 95 % interval (is the gap larger, beyond the maps drawn?)."""
    return _bootstrap(lambda z, d, z0, d0: (z / d) - (z0 / d0), z, d, z0, d0)


def main() -> None:
    ap = argparse.ArgumentParser(description="Compare policies on the same held-out generated maps, paired.")
    ap.add_argument("--checkpoints", nargs="+", type=Path, required=True, help="policy .pt files; the first is the reference")
    ap.add_argument("--generate", type=int, default=50, help="number of generated maps (default 50)")
    ap.add_argument("--seed", type=int, nargs="+", default=[5000],
                    help="first map seed of each map set (maps seed..seed+generate-1; several pool their sets; default 5000)")
    ap.add_argument("--maps", type=Path, nargs="+", help="instead of --generate/--seed: map folders (e.g. generated "
                    "buildings, `bwexplore maps generate --style office`), pooled; every map of each")
    ap.add_argument("--robots", type=int, nargs="+", default=[4, 8], help="team sizes (default 4 8)")
    ap.add_argument("--workers", type=int, default=2, help="episode processes (default 2)")
    ap.add_argument("--out", type=Path, default=Path("runs/select"), help="folder for records and tables (reused)")
    ap.add_argument("--ablation", action="store_true", help="also run each policy with the message vectors zeroed")
    a = ap.parse_args()
    for ck in a.checkpoints:
        if not ck.is_file():
            sys.exit(f"error: {ck}: no such checkpoint")
    starts = sorted(a.seed)
    if any(s1 < s0 + a.generate for s0, s1 in zip(starts, starts[1:])):
        sys.exit(f"error: --seed {' '.join(map(str, a.seed))}: map sets of {a.generate} overlap (a map would count twice)")
    for start, stop, what in RESERVED_MAPS:
        hit = [s for s in a.seed if s < stop and start < s + a.generate]
        if hit:
            print(f"warning: --seed {' '.join(map(str, hit))}: these maps overlap {what} (seeds {start}-{stop - 1}); "
                  "a policy selected on them is not judged on maps it was not chosen on", file=sys.stderr)
    a.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for k, ck in enumerate(a.checkpoints):
        name = f"{k:02d}_{ck.parent.parent.name}_{ck.stem}" if ck.parent.name == "policies" else f"{k:02d}_{ck.stem}"
        print(f"[{k + 1}/{len(a.checkpoints)}] {ck}", file=sys.stderr)
        results[ck] = {False: {}, True: {}}
        for seed in (a.maps or a.seed):
            tag = (f"_{Path(seed).name}" if a.maps else "") if len(a.maps or a.seed) > 1 else ""  # one set: the folders earlier runs wrote
            results[ck][False] |= run_bench(ck, a.out / f"{name}{tag}", a, seed, False)
            if a.ablation:
                results[ck][True] |= run_bench(ck, a.out / f"{name}{tag}_zero", a, seed, True)
    ref = results[a.checkpoints[0]][False]
    head = ("| policy | N | maps | success | D (m) | 95 % CI | paired vs first (m) | 95 % CI | median paired (m) | shorter on "
            "| D vs first | 95 % CI |")
    if a.ablation:
        head += " zero-vector gap | 95 % CI | gap vs first (points) | 95 % CI |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    table = []
    for ck in a.checkpoints:
        for n in a.robots:
            keys = sorted(k for k in ref if k[1] == n and k in results[ck][False])
            d = np.array([float(results[ck][False][k]["D_m"]) for k in keys])
            d0 = np.array([float(ref[k]["D_m"]) for k in keys])
            ok = np.mean([results[ck][False][k]["success"] == "True" for k in keys])
            lo, hi = interval(d)
            plo, phi = interval(d - d0)
            # one failed episode (~1000 m) moves a 50-map mean by 20 m: the median paired difference
            # and the share of maps where this policy is shorter than the reference are not moved by it
            med, wins = float(np.median(d - d0)), float(np.mean(d < d0 - 1e-6))
            ratio, rlo, rhi = ratio_interval(d, d0)
            row = {"policy": str(ck), "N": n, "maps": len(keys), "success": ok, "D": d.mean(), "D_lo": lo, "D_hi": hi,
                   "paired": (d - d0).mean(), "paired_lo": plo, "paired_hi": phi, "paired_median": med, "shorter": wins,
                   "vs_first_pct": ratio, "vs_first_lo": rlo, "vs_first_hi": rhi}
            line = (f"| {ck} | {n} | {len(keys)} | {ok:.0%} | {d.mean():.1f} | {lo:.1f}-{hi:.1f} | {(d - d0).mean():+.1f} | "
                    f"{plo:+.1f} to {phi:+.1f} | {med:+.1f} | {wins:.0%} | {ratio:+.1f} % | {rlo:+.1f} to {rhi:+.1f} % |")
            if a.ablation:
                z = np.array([float(results[ck][True][k]["D_m"]) for k in keys])
                z0 = np.array([float(results[a.checkpoints[0]][True][k]["D_m"]) for k in keys])
                gap, zlo, zhi = ratio_interval(z, d)
                dg, dlo, dhi = gap_difference(z, d, z0, d0)
                row |= {"zero_D": z.mean(), "zero_pct": gap, "zero_lo": zlo, "zero_hi": zhi,
                        "gap_vs_first": dg, "gap_vs_first_lo": dlo, "gap_vs_first_hi": dhi}
                line += f" {gap:+.1f} % | {zlo:+.1f} to {zhi:+.1f} % | {dg:+.1f} | {dlo:+.1f} to {dhi:+.1f} |"
            lines.append(line)
            table.append(row)
    text = "\n".join(lines)
    print(text)
    (a.out / "select.md").write_text(text + "\n")
    with open(a.out / "select.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    plot(table, a.robots, a.out / "select.png")


def plot(table: list[dict], robots: list[int], out: Path) -> None:
    """D per policy (in the order given) with its 95 % interval, a line per team size; failed maps
    count with their 128-step D, so a policy that fails maps stands out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["policy"] for r in table))
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(names) + 2), 4))
    for k, n in enumerate(robots):
        rows = [next(r for r in table if r["policy"] == p and r["N"] == n) for p in names]
        x = np.arange(len(names)) + (k - (len(robots) - 1) / 2) * 0.12
        d = np.array([r["D"] for r in rows])
        err = np.array([[r["D"] - r["D_lo"] for r in rows], [r["D_hi"] - r["D"] for r in rows]])
        ax.errorbar(x, d, yerr=err, fmt="o-", capsize=3, label=f"N = {n}")
        for xi, r in zip(x, rows):
            if r["success"] < 1:
                ax.annotate(f"{r['success']:.0%}", (xi, r["D_hi"]), fontsize=7, ha="center", va="bottom")
    ax.set_xticks(np.arange(len(names)), [Path(p).stem for p in names], rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("D (m), mean and 95 % interval")
    ax.set_title("held-out selection maps (labels: success where below 100 %)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
