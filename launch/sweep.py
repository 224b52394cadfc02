"""Exploration quality against link quality and bytes: a grid of links x planners x team sizes.

Every grid cell is a bench run (``launch.bench``) on one link setting: the same episode function,
the same settings-keyed, atomically written episode records (``OUT/episodes/*.json``), so a sweep
resumes where it stopped, shares nothing with a run whose settings differ, and can be extended
(another loss value runs only the new cells). Episodes run on local worker processes or, with an
``address``, as Ray tasks on a cluster (the records are written here, by the driver).

Outputs: ``sweep.csv`` (one row per episode, the link's settings as columns), ``summary.csv`` and
``table.md`` (per cell: success with its Wilson interval, D with the 95 % interval of its mean,
bytes per robot per step), and three plots: ``pareto.png`` (D against bytes sent per robot per
step, log x, one marker per planner and message format, the front of non-dominated points drawn),
``loss.png`` and ``bandwidth.png`` (D and success against loss, and against bandwidth, with bands);
one set per team size (``_N8``) and per swept latency / burst / range group when there are several.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from agent.planners import LEARNED
from comms.link import LinkConfig
from launch.bench import (BenchSpec, _read_record, attach_oracle, checkpoint_hash, episode_key, episode_settings,
                          run_one, run_oracles)

FIELDS = ["map", "planner", "format", "robots", "seed", "bandwidth_bps", "loss", "latency_ms", "gilbert", "range_m",
          "success", "explored_rate", "steps", "D_m", "D_oracle_m", "D_over_oracle", "bytes_per_robot_step", "UV_bytes",
          "DV_bytes", "wall_s"]


class SweepError(RuntimeError):
    """Episodes of a sweep that raised (the rest were saved)."""


@dataclass(frozen=True)
class Variant:
    """A planner as the sweep compares it: its name and, for ``learned``, the message format and
    when it sends its vector (``agent.send_policy``)."""

    planner: str
    message_format: str = "f32"
    send_policy: str = "always"

    @property
    def format_label(self) -> str:
        """The rows' ``format`` column: the message format, then ``@POLICY`` when not always."""
        return format_label(self.message_format, self.send_policy)

    @property
    def label(self) -> str:
        return self.planner if self.format_label == "f32" else f"{self.planner}:{self.format_label}"

    @classmethod
    def parse(cls, text: str) -> "Variant":
        """'learned', 'learned:q8', 'learned:q4@event:100:16', 'mtsp' ..."""
        head, _, send = text.partition("@")
        name, _, fmt = head.partition(":")
        return cls(name, fmt or "f32", send or "always")


def format_label(message_format: str, send_policy: str) -> str:
    return message_format if send_policy == "always" else f"{message_format}@{send_policy}"


@dataclass(frozen=True)
class SweepSpec:
    maps: list[str]  # file paths, or "generated:SEED"
    variants: list[Variant]
    robots: list[int]
    links: list[LinkConfig]  # the grid's cells, in order
    threshold: float = 0.95
    max_steps: int = 128
    seed: int = 0
    checkpoint: str | None = None
    paper_maps: bool = False
    oracle: bool = True  # each map's oracle reference (launch.bench.run_oracles, cached) and D / D_oracle

    def bench_spec(self, v: Variant, link: LinkConfig) -> BenchSpec:
        return BenchSpec(self.maps, [v.planner], self.robots, self.threshold, self.max_steps, self.seed, link,
                         paper_maps=self.paper_maps, checkpoint=self.checkpoint, message_format=v.message_format,
                         send_policy=v.send_policy)

    def tasks(self) -> list[tuple[BenchSpec, int, str, str, int]]:
        return [(self.bench_spec(v, link), k, m, v.planner, n)
                for link in self.links for n in self.robots for v in self.variants for k, m in enumerate(self.maps)]


def link_grid(base: LinkConfig, bandwidths: list[float | None], losses: list[float], latencies_s: list[float],
              gilberts: list[tuple[float, float] | None], ranges_m: list[float | None]) -> list[LinkConfig]:
    """Every combination of the swept link settings, the others as in ``base``."""
    return [replace(base, bandwidth_bps=b, loss=p, latency_s=lat, gilbert=g, range_m=r).validate()
            for b, p, lat, g, r in itertools.product(bandwidths, losses, latencies_s, gilberts, ranges_m)]


def _remote_run(task):  # a module-level function: Ray and process pools both pickle it by name
    """A sweep episode in a Ray task, a pool worker or this process: its entry point."""
    from agent.inference import limit_blas_threads

    limit_blas_threads()  # one BLAS thread per episode process (agent.inference)
    spec, k, m, p, n = task
    return run_one(spec, k, m, p, n)


def run_sweep(spec: SweepSpec, out: Path, workers: int = 1, address: str | None = None,
              progress: bool = True) -> list[dict]:
    """Run the cells' missing episodes (records whose every setting matches are reused), then write
    the tables and plots. Returns the per-episode rows."""
    ep_dir = out / "episodes"
    ep_dir.mkdir(parents=True, exist_ok=True)
    ck = checkpoint_hash(spec.checkpoint) if any(v.planner in LEARNED for v in spec.variants) else None
    done: list[tuple[dict, dict]] = []
    todo = []
    for task in spec.tasks():
        bspec, k, m, p, n = task
        settings = episode_settings(bspec, k, m, p, n, ck)
        path = ep_dir / f"{episode_key(settings)}.json"
        rec = _read_record(path)
        if rec is not None and rec.get("settings") == settings:
            done.append((rec, settings))
        else:
            todo.append((task, path, settings))
    bar = tqdm(total=len(todo), desc="sweep episodes", unit="ep", disable=not progress or not todo, smoothing=0.05)

    def finish(rec: dict, path: Path, settings: dict) -> None:
        rec = rec | {"settings": settings}
        tmp = Path(str(path) + ".tmp")
        tmp.write_text(json.dumps(rec))
        os.replace(tmp, path)  # atomic: a killed sweep never leaves a half-written record
        done.append((rec, settings))
        bar.update()

    failed: list[str] = []  # an episode that raises fails the sweep, after every other one is saved

    def attempt(get, path: Path, settings: dict) -> None:
        try:
            rec = get()
        except Exception as exc:  # noqa: BLE001 -- reported below with its episode
            failed.append(f"{path.stem}: {type(exc).__name__}: {exc}")
            bar.update()
            return
        finish(rec, path, settings)

    if address is not None:
        import ray

        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        remote = ray.remote(_remote_run)
        refs = {remote.remote(t): (path, s) for t, path, s in todo}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            attempt(lambda: ray.get(ready[0]), *refs[ready[0]])
    elif workers <= 1:
        for t, path, s in todo:
            attempt(lambda t=t: _remote_run(t), path, s)
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futs = {pool.submit(_remote_run, t): (path, s) for t, path, s in todo}
            try:
                for f in as_completed(futs):
                    attempt(f.result, *futs[f])
            except BaseException:  # Ctrl-C: what finished is saved; drop what has not started
                pool.shutdown(wait=False, cancel_futures=True)
                raise
    bar.close()
    if failed:
        raise SweepError(f"{len(failed)} of {len(todo)} sweep episodes failed (the others are saved; rerun "
                           f"to retry only these): {failed[0]}")
    links = {json.dumps(link.describe(), sort_keys=True): i for i, link in enumerate(spec.links)}
    variants = {(v.planner, v.format_label): i for i, v in enumerate(spec.variants)}
    done.sort(key=lambda rs: (links.get(json.dumps(rs[1]["link"], sort_keys=True), 1 << 30),
                              spec.robots.index(rs[1]["robots"]),
                              variants.get((rs[1]["planner"], _format_of(rs[1])), 1 << 30), rs[1]["seed"]))
    rows = [_row(rec, s) for rec, s in done]
    if spec.oracle:  # one per (map, N, seed), whatever the link or planner
        attach_oracle(rows, run_oracles(spec.bench_spec(spec.variants[0], spec.links[0]), out, workers, progress))
    write_outputs(rows, out)
    return rows


def _format_of(settings: dict) -> str:
    return format_label(settings.get("message_format", "f32"), settings.get("send_policy", "always"))


def _cell_key(r: dict) -> tuple:
    return (r["bandwidth_bps"], r["loss"], r["latency_ms"], str(r["gilbert"]), r["range_m"], r["robots"],
            r["planner"], r["format"], r["seed"])


def _row(rec: dict, settings: dict) -> dict:
    link = settings["link"]
    steps = max(int(rec.get("steps", 0)), 1)
    n = int(rec["robots"])
    up_total = rec.get("UV_total_bytes")  # every robot's upload, when the episode recorded it
    per_step = (up_total / n if up_total is not None else rec.get("UV_bytes", 0)) / steps
    return {"map": rec["map"], "planner": rec["planner"], "format": _format_of(settings),
            "robots": n, "seed": rec["seed"], "bandwidth_bps": link.get("bandwidth_bps"), "loss": link.get("loss", 0.0),
            "latency_ms": round(1e3 * float(link.get("latency_s", 0.0)), 3), "gilbert": link.get("gilbert"),
            "range_m": link.get("range_m"), "success": bool(rec.get("success")),
            "explored_rate": rec.get("explored_rate"), "steps": rec.get("steps"), "D_m": rec.get("D_m"),
            "bytes_per_robot_step": round(per_step, 2), "UV_bytes": rec.get("UV_bytes"), "DV_bytes": rec.get("DV_bytes"),
            "wall_s": rec.get("wall_s")}


# ---------------------------------------------------------------- statistics
from launch.stats import mean_ci, wilson  # noqa: E402,F401  (the one interval method)


def summarize(rows: list[dict]) -> list[dict]:
    """One row per (link cell, N, planner, format): the cell's aggregates over maps."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(_cell_key(r)[:-1], []).append(r)
    out = []
    for key, rs in groups.items():
        d, d_ci = mean_ci([r["D_m"] for r in rs])
        wins = sum(r["success"] for r in rs)
        lo, hi = wilson(wins, len(rs))
        b, b_ci = mean_ci([r["bytes_per_robot_step"] for r in rs])
        ratios = [r["D_over_oracle"] for r in rs if r.get("D_over_oracle") is not None]
        out.append({"bandwidth_bps": key[0], "loss": key[1], "latency_ms": key[2], "gilbert": key[3],
                    "range_m": key[4], "robots": key[5], "planner": key[6], "format": key[7], "maps": len(rs),
                    "success": wins / len(rs), "success_lo": lo, "success_hi": hi, "D_m": d, "D_ci95_m": d_ci,
                    "explored": float(np.mean([r["explored_rate"] for r in rs])),
                    "D_over_oracle": float(np.mean(ratios)) if ratios else None,
                    "bytes_per_robot_step": b, "bytes_ci95": b_ci})
    return out


def label(s: dict) -> str:
    return s["planner"] if s["format"] == "f32" else f"{s['planner']}:{s['format']}"


def rate_text(bps: float | None) -> str:
    if bps is None:
        return "unlimited"
    for unit, div in (("Mbps", 1e6), ("kbps", 1e3)):
        if bps >= div:
            return f"{bps / div:g} {unit}"
    return f"{bps:g} bps"


# ---------------------------------------------------------------- outputs
def write_outputs(rows: list[dict], out: Path) -> None:
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        w.writerows(rows)
    summary = summarize(rows)
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, list(summary[0]) if summary else ["planner"])
        w.writeheader()
        w.writerows(summary)
    (out / "table.md").write_text(table_markdown(summary))
    if summary:
        plot(summary, out)


def table_markdown(summary: list[dict]) -> str:
    head = ("| bandwidth | loss | latency (ms) | N | planner | maps | success (95% CI) | D (m) +- 95% CI | D / oracle "
            "| explored | bytes / robot / step |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n")
    lines = [f"| {rate_text(s['bandwidth_bps'])} | {s['loss']:g} | {s['latency_ms']:g} | {s['robots']} | {label(s)} "
             f"| {s['maps']} | {100 * s['success']:.0f}% ({100 * s['success_lo']:.0f}-{100 * s['success_hi']:.0f}) "
             f"| {s['D_m']:.1f} +- {s['D_ci95_m']:.1f} | {_ratio(s['D_over_oracle'])} | {100 * s['explored']:.1f}% "
             f"| {s['bytes_per_robot_step']:.4g} |"
             for s in summary]
    extra = [f"{k} {v}" for k, v in (("gilbert", {s['gilbert'] for s in summary}),
                                      ("range_m", {s['range_m'] for s in summary})) if v != {None} and v != {"None"}]
    note = ("\nD: the worst robot's travel distance (the paper's convention), mean over maps, failed episodes "
            "included at their final D; D / oracle: mean over maps of D over the map's oracle reference (a plan made "
            "knowing the true map; agent.oracle); bytes: upload per robot per step." + (f" Also swept: {'; '.join(extra)}." if extra else ""))
    return head + "\n".join(lines) + "\n" + note + "\n"


def _ratio(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats in both coordinates (fewer bytes and shorter D)."""
    keep = []
    for i, (x, y) in enumerate(points):
        if not any((x2 <= x and y2 <= y) and (x2 < x or y2 < y) for j, (x2, y2) in enumerate(points) if j != i):
            keep.append(i)
    return sorted(keep, key=lambda i: points[i][0])


def plot(summary: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = sorted({label(s) for s in summary})
    colours = {lab: plt.cm.tab10(i % 10) for i, lab in enumerate(labels)}
    markers = dict(zip(labels, "osD^vP*Xh<>"))
    # one set of plots per team size and per (latency, bursts, range) group: lines never mix them
    group = lambda s: (s["robots"], s["latency_ms"], str(s["gilbert"]), s["range_m"])  # noqa: E731
    keys = sorted({group(s) for s in summary}, key=str)
    many_n = len({k[0] for k in keys}) > 1
    many_links = len({k[1:] for k in keys}) > 1
    for key in keys:
        n, lat, gil, rng = key
        sub = [s for s in summary if group(s) == key]
        suffix = (f"_N{n}" if many_n else "") + (f"_lat{lat:g}_gil{gil}_range{rng}".replace(" ", "")
                                                  .replace("[", "").replace("]", "").replace(",", "-")
                                                  if many_links else "")
        _plot_pareto(plt, sub, labels, colours, markers, out / f"pareto{suffix}.png", n)
        _plot_axis(plt, sub, labels, colours, markers, "loss", out / f"loss{suffix}.png", n)
        _plot_axis(plt, sub, labels, colours, markers, "bandwidth_bps", out / f"bandwidth{suffix}.png", n)


def _plot_pareto(plt, sub, labels, colours, markers, path: Path, n: int) -> None:
    """Every planner variant in every cell (small, faded) and on the best link of the grid (large,
    labelled, with its 95 % intervals); the front joins the non-dominated best-link points."""
    best = min(sub, key=lambda s: (s["loss"], -(s["bandwidth_bps"] or math.inf), s["latency_ms"]))
    cell = lambda s: (s["bandwidth_bps"], s["loss"], s["latency_ms"], s["gilbert"], s["range_m"])  # noqa: E731
    fig, ax = plt.subplots(figsize=(8, 5.5))
    for s in sub:
        ax.scatter(max(s["bytes_per_robot_step"], 1e-1), s["D_m"], color=colours[label(s)], marker=markers[label(s)],
                   alpha=0.25, s=18)
    top = [s for s in sub if cell(s) == cell(best)]
    for s in top:
        lab = label(s)
        ax.errorbar(max(s["bytes_per_robot_step"], 1e-1), s["D_m"], yerr=s["D_ci95_m"], xerr=s["bytes_ci95"],
                    color=colours[lab], marker=markers[lab], ms=10, capsize=3, ls="none",
                    mfc=colours[lab] if s["success"] >= 1.0 else "white",
                    label=f"{lab} ({100 * s['success']:.0f}% success)")
    ok = [s for s in top if s["success"] >= 1.0]  # a planner that leaves maps unexplored is on no front
    pts = [(max(s["bytes_per_robot_step"], 1e-1), s["D_m"]) for s in ok]
    front = pareto_front(pts)
    if len(front) > 1:
        ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "k--", lw=1,
                label="Pareto front (planners exploring every map)")
    ax.set_xscale("log")
    ax.set_xlabel("bytes sent per robot per step (log)")
    ax.set_ylabel("D: worst robot's distance (m), mean over maps")
    ax.set_title(f"N = {n}: exploration cost against bytes sent\nlarge: {rate_text(best['bandwidth_bps'])} link, loss "
                 f"{best['loss']:g} (95 % intervals); faded: every other link of the sweep; hollow: some maps not explored",
                 fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _plot_axis(plt, sub, labels, colours, markers, axis: str, path: Path, n: int) -> None:
    """Two rows (D, success) x one column per value of the other axis; x = ``axis``; bands = 95 %."""
    other = "bandwidth_bps" if axis == "loss" else "loss"
    cols = sorted({s[other] for s in sub}, key=lambda v: -math.inf if v is None else v)
    if other == "bandwidth_bps":
        cols = sorted(cols, key=lambda v: -(v or math.inf))
    fig, axes = plt.subplots(2, len(cols), figsize=(3.6 * len(cols) + 1, 6.5), squeeze=False, sharey="row")
    xs_all = sorted({s[axis] for s in sub}, key=lambda v: math.inf if v is None else v)
    finite = [v for v in xs_all if v is not None]
    unlimited_x = (max(finite) * 10 if finite else 1.0)

    def xpos(v):
        return unlimited_x if v is None else v

    for c, val in enumerate(cols):
        for lab in labels:
            pts = sorted((s for s in sub if s[other] == val and label(s) == lab), key=lambda s: xpos(s[axis]))
            if not pts:
                continue
            x = [xpos(s[axis]) for s in pts]
            d = np.array([s["D_m"] for s in pts])
            ci = np.array([s["D_ci95_m"] for s in pts])
            axes[0][c].plot(x, d, marker=markers[lab], color=colours[lab], label=lab)
            axes[0][c].fill_between(x, d - ci, d + ci, color=colours[lab], alpha=0.15)
            axes[1][c].plot(x, [100 * s["success"] for s in pts], marker=markers[lab], color=colours[lab])
            axes[1][c].fill_between(x, [100 * s["success_lo"] for s in pts], [100 * s["success_hi"] for s in pts],
                                    color=colours[lab], alpha=0.15)
        title = f"bandwidth {rate_text(val)}" if other == "bandwidth_bps" else f"loss {val:g}"
        axes[0][c].set_title(title, fontsize=10)
        for r in (0, 1):
            axes[r][c].grid(alpha=0.3)
            if axis == "bandwidth_bps":
                axes[r][c].set_xscale("log")
                ticks = [xpos(v) for v in xs_all]
                axes[r][c].set_xticks(ticks, [rate_text(v).replace(" ", "\n") for v in xs_all], fontsize=7)
        axes[1][c].set_xlabel("loss probability" if axis == "loss" else "bandwidth (bits/s, log)")
    axes[0][0].set_ylabel("D (m), mean, 95% band")
    axes[1][0].set_ylabel("success (% of maps), Wilson 95%")
    axes[1][0].set_ylim(-5, 105)
    axes[0][-1].legend(fontsize=8)
    fig.suptitle(f"N = {n}: D and success against {'loss' if axis == 'loss' else 'bandwidth'}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
