"""The paper-table benchmark: every (map, planner, N) episode, in parallel, resumable.

Each finished episode is one JSON file under ``OUT/episodes/``, named and keyed by every setting
that made it (map, planner, N, episode seed, threshold, max steps, the whole link model, and the
checkpoint's content hash for the learned planners); a rerun reuses an episode only when all of
them match, so an interrupted benchmark continues where it stopped and a changed setting never
mixes old numbers in. With ``BenchSpec.oracle`` every record also gets the oracle reference of its
map (``agent.oracle``: a viewpoint cover and min-max routes on the known true map), computed once
per (map, N, seed) and cached under ``OUT/oracle/`` keyed the same way by every setting that made
it. Aggregates: ``episodes.csv``, ``table.md`` (the paper's layout, its numbers
beside ours, its header written from the episodes' own settings), ``distance.png``, ``bytes.png``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from agent.planners import LEARNED, PLANNERS
from launch.stats import mean_ci
from world.mapref import MapRef
from comms.link import LinkConfig

# DESIGN.md section 4: the paper's results (theta = 0.95, its 100 test maps), MB
PAPER = {
    ("mtsp", 4): {"D": (200.8, 44.0), "UV": 656.2, "DV": 1791.1},
    ("mtsp", 8): {"D": (182.2, 41.7), "UV": 554.7, "DV": 3303.1},
    ("learned-global", 4): {"D": (182.2, 35.6), "UV": 679.2, "DV": 2037.7},
    ("learned-global", 8): {"D": (150.1, 47.5), "UV": 516.6, "DV": 3616.4},
    ("learned", 4): {"D": (205.7, 64.6), "UV": 5.7, "DV": 17.2},
    ("learned", 8): {"D": (168.9, 84.5), "UV": 4.5, "DV": 32.0},
}
def format_of(planner: str, message_format: str) -> str:
    """The message format a planner of a bench runs with: the bench's where the planner takes it."""
    return message_format if message_format in PLANNERS[planner].message_formats else "f32"


PAPER_NAMES = {"mtsp": "mtsp_based", "learned-global": "global_map", "learned": "ours"}
CSV_FIELDS = ["map", "planner", "robots", "seed", "success", "done_reason", "explored_rate", "free_area_m2",
              "explorable_area_m2", "explored_area_m2", "steps", "D_m", "worst_robot",
              "UV_bytes", "DV_bytes", "UV_z_bytes", "DV_z_bytes", "T_ms", "sim_time_s", "wall_s", "missed_deadlines",
              "rule_overrides", "D_oracle_m", "D_over_oracle"]
ORACLE_FIELDS = ("D_oracle_m", "D_over_oracle")  # empty in the CSV when the oracle is off
BLANK_WHEN_MISSING = (*ORACLE_FIELDS, "rule_overrides")  # records made before it was counted: empty, not 0


class BenchError(ValueError):
    """A benchmark argument that cannot be used."""


@dataclass(frozen=True)
class BenchSpec:
    maps: list[str]  # file paths, or "generated:SEED"
    planners: list[str]
    robots: list[int]
    threshold: float = 0.95
    max_steps: int = 128
    seed: int = 0
    link: LinkConfig = field(default_factory=LinkConfig)
    paper_maps: bool = False
    checkpoint: str | None = None  # policy of the learned planners (None = shipped)
    message_ablation: str | None = None  # learned planners: 'zero' / 'shuffle' the received vectors
    message_format: str = "f32"  # learned planner: f32 / f16 / q8 / q4
    send_policy: str = "always"  # learned planners: when vectors go out (agent.send_policy)
    oracle: bool = True  # also compute each map's oracle reference D (agent.oracle) and D / D_oracle

    def tasks(self) -> list[tuple[int, str, str, int]]:
        return [(k, m, p, n) for k, m in enumerate(self.maps) for n in self.robots for p in self.planners]


def checkpoint_hash(path: str | None) -> str:
    """Content hash of a policy checkpoint (the shipped one when None): a retrained file is a new setting."""
    from agent.inference import file_sha256
    from agent.planners import DEFAULT_CHECKPOINT

    return file_sha256(Path(path or DEFAULT_CHECKPOINT))[:16]


def episode_settings(spec: BenchSpec, k: int, map_name: str, planner: str, n: int, ck_hash: str | None) -> dict:
    """Every setting that decides an episode's numbers (its identity for resuming), the planner's
    decision-logic version among them (from version 2 on: version-1 records keep their keys)."""
    from agent.planners import planner_version

    from world.world import WORLD_VERSION

    version = {"planner_version": planner_version(planner)} if planner_version(planner) > 1 else {}
    return version | {"world_version": WORLD_VERSION, "map_sha256": _map_digest(map_name), "map": map_name, "planner": planner, "robots": n, "seed": spec.seed + k, "threshold": spec.threshold,
            "max_steps": spec.max_steps, "link": spec.link.describe(),
            "checkpoint_sha256": ck_hash if planner in LEARNED else None,
            "message_ablation": spec.message_ablation if planner in LEARNED else None,
            "message_format": format_of(planner, spec.message_format)} | (
        {"send_policy": spec.send_policy} if spec.send_policy != "always" and planner in LEARNED else {})


def _map_digest(map_name: str) -> str | None:
    return MapRef(map_name).digest()


def episode_key(settings: dict) -> str:
    m = settings["map"]
    stem = MapRef(m).stem
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:10]
    return f"{stem}__{settings['planner']}__N{settings['robots']}__{digest}"


def _load_map(map_name: str):
    return MapRef(map_name).load()


def _map_label(map_name: str) -> str:
    """The map's name in records and tables."""
    return MapRef(map_name).label


def oracle_settings(spec: BenchSpec, k: int, map_name: str, n: int) -> dict:
    """Every setting that decides an oracle result (its identity in the cache): the map, N, the
    episode seed (it places the robots), the threshold, the world's sensing and lattice, the search
    and the algorithm's version. Planner, link and step limit play no part."""
    from agent.oracle import ORACLE_VERSION, OracleSearch
    from world.world import WorldConfig

    w = WorldConfig(threshold=spec.threshold, max_steps=spec.max_steps)
    return {"map": map_name, "planner": "oracle", "robots": n, "seed": spec.seed + k, "threshold": spec.threshold,
            "sensor_range_m": w.sensor_range_m, "node_spacing_m": w.node_spacing_m,
            "search": OracleSearch().describe(), "oracle_version": ORACLE_VERSION}


def _oracle_worker(args: tuple) -> tuple[tuple[str, int, int], dict]:
    from agent.oracle import OracleSearch, oracle_distance
    from world.world import WorldConfig

    map_name, path, settings = args
    world = WorldConfig(sensor_range_m=settings["sensor_range_m"], node_spacing_m=settings["node_spacing_m"],
                        threshold=settings["threshold"])
    res = oracle_distance(_load_map(map_name), settings["robots"], settings["seed"], world,
                          OracleSearch(**settings["search"]))
    rec = res.to_dict() | {"settings": settings}
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(rec))
    os.replace(tmp, path)
    return (_map_label(map_name), settings["robots"], settings["seed"]), rec


def run_one(spec: BenchSpec, k: int, map_name: str, planner: str, n: int) -> dict:
    """One episode; the record holds the worst robot's numbers (the paper's convention)."""
    from agent.episode import Episode, EpisodeConfig
    from agent.planners import make_planner
    from comms.schema import DELTA_KINDS, MAP_KINDS, Payload, RobotMessage
    from world.world import WorldConfig

    gmap = _load_map(map_name)
    seed = spec.seed + k
    cfg = EpisodeConfig(n_robots=n, seed=seed, world=WorldConfig(threshold=spec.threshold, max_steps=spec.max_steps),
                        link=spec.link, send_policy=spec.send_policy if planner in LEARNED else "always")
    zup = np.zeros(n, np.int64)  # what the map messages would cost zlib-compressed (reported only here)

    def count_compressed(ep, rec) -> None:
        for r in ep.robots:
            m = r.sent
            if m is not None and m.kind in MAP_KINDS and m.step == rec.step - 1:
                if m.kind in DELTA_KINDS:  # already compressed: its real size
                    zup[r.robot] += len(m.encode())
                    continue
                z = Payload.map(m.belief(), compress=True)
                zup[r.robot] += len(RobotMessage.of(m.sender, m.step, m.x, m.y, m.node, z).encode())

    t0 = time.perf_counter()
    ablation = spec.message_ablation if planner in LEARNED else None
    fmt = format_of(planner, spec.message_format)
    ep = Episode(gmap, lambda i: make_planner(planner, spec.checkpoint, ablation, fmt), cfg, on_step=count_compressed)
    shares_map = ep.robots[0].planner.shares_map
    s = ep.run()
    wall = time.perf_counter() - t0
    worst = int(np.argmax(s["distance_per_robot_m"]))
    uv, dv = s["upload_bytes"], s["download_bytes"]
    if shares_map:  # a receiver downloads the others' messages: scale by their compression ratio
        ratio = [zup[i] / uv[i] if uv[i] else 0.0 for i in range(n)]
        zdown = [int(round(dv[i] * np.mean([ratio[j] for j in range(n) if j != i] or [1.0]))) for i in range(n)]
    else:
        zup, zdown = uv, dv
    return {
        "map": _map_label(map_name),
        "planner": planner, "robots": n, "seed": seed, "success": s["success"],
        "done_reason": s["done_reason"], "explored_rate": s["explored_rate"], "free_area_m2": s["free_area_m2"],
        "explorable_area_m2": s["explorable_area_m2"], "explored_area_m2": s["explored_area_m2"],
        "steps": s["steps"], "D_m": s["distance_max_m"], "worst_robot": worst,
        "UV_bytes": uv[worst], "DV_bytes": dv[worst], "UV_total_bytes": int(sum(uv)), "UV_z_bytes": int(zup[worst]), "DV_z_bytes": int(zdown[worst]),
        "T_ms": round(float(np.mean(s["planning_time_s_per_robot"])) * 1e3, 4),
        "sim_time_s": s["sim_time_s"], "wall_s": round(wall, 3),
        "missed_deadlines": int(sum(s["missed_deadlines"])),  # 0 in-process; kept so CSVs of runs line up
        # how often the planner's rules overrode its policy, all robots (learned: loop rules; others 0)
        "rule_overrides": int(sum(sum(e.values()) for e in s["planner_events_per_robot"])),
    }


def _worker(args: tuple) -> tuple[str, dict]:
    """A bench episode in a pool worker (or in this process for --workers 1): its entry point."""
    from agent.inference import limit_blas_threads

    limit_blas_threads()  # one BLAS thread per episode process (agent.inference)
    spec, k, m, p, n, path, settings = args
    rec = run_one(spec, k, m, p, n) | {"settings": settings}
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(rec))
    os.replace(tmp, path)  # atomic: a killed run never leaves a half-written record
    return str(path), rec


def _read_record(path: Path) -> dict | None:
    """A finished episode's record, or None when there is none or it is damaged (then it runs again)."""
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _run_all(fn, todo: list, workers: int, desc: str, progress: bool) -> list:
    out = []
    bar = tqdm(total=len(todo), desc=desc, unit=desc[:2], disable=not progress or not todo)
    if workers <= 1:
        for t in todo:
            out.append(fn(t))
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futs = [pool.submit(fn, t) for t in todo]
            for f in as_completed(futs):
                out.append(f.result())
                bar.update()
    bar.close()
    return out


def run_oracles(spec: BenchSpec, out: Path, workers: int = 1, progress: bool = True) -> dict:
    """The oracle result of every (map, N, seed) of the spec, from ``OUT/oracle/`` where a cached one
    has exactly these settings, else computed (and cached). Keyed by (map label, N, seed)."""
    or_dir = out / "oracle"
    or_dir.mkdir(parents=True, exist_ok=True)
    found, todo = {}, []
    for k, m in enumerate(spec.maps):
        for n in spec.robots:
            settings = oracle_settings(spec, k, m, n)
            path = or_dir / f"{episode_key(settings)}.json"
            rec = _read_record(path)
            if rec is not None and rec.get("settings") == settings:
                found[(_map_label(m), n, settings["seed"])] = rec
            else:
                todo.append((m, path, settings))
    found.update(_run_all(_oracle_worker, todo, workers, "oracle", progress))
    return found


def attach_oracle(records: list[dict], oracles: dict) -> None:
    """Adds D_oracle_m and D_over_oracle (this episode's D / its map's D_oracle) to each record."""
    for r in records:
        o = oracles.get((r["map"], r["robots"], r["seed"]))
        if o is None:
            continue
        r["D_oracle_m"] = o["d_oracle_m"]
        r["D_over_oracle"] = round(r["D_m"] / o["d_oracle_m"], 4) if o["d_oracle_m"] > 0 else None


def run_bench(spec: BenchSpec, out: Path, workers: int = 1, progress: bool = True) -> list[dict]:
    ep_dir = out / "episodes"
    ep_dir.mkdir(parents=True, exist_ok=True)
    todo, records = [], []
    ck_hash = checkpoint_hash(spec.checkpoint) if any(p in LEARNED for p in spec.planners) else None
    for k, m, p, n in spec.tasks():
        settings = episode_settings(spec, k, m, p, n, ck_hash)
        path = ep_dir / f"{episode_key(settings)}.json"
        rec = _read_record(path)
        if rec is not None and rec.get("settings") == settings:
            records.append(rec)
            continue
        todo.append((spec, k, m, p, n, path, settings))
    records += [rec for _, rec in _run_all(_worker, todo, workers, "episodes", progress)]
    order = {(_map_label(m), p, n): i for i, (_, m, p, n) in enumerate(spec.tasks())}
    records.sort(key=lambda r: order.get((r["map"], r["planner"], r["robots"]), 1 << 30))
    for r in records:  # the oracle columns are never part of an episode's cached record
        for key in ORACLE_FIELDS:
            r.pop(key, None)
    if spec.oracle:
        attach_oracle(records, run_oracles(spec, out, workers, progress))
    write_outputs(records, spec, out)
    return records


def write_outputs(records: list[dict], spec: BenchSpec, out: Path) -> None:
    with open(out / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, CSV_FIELDS)
        w.writeheader()
        for r in records:
            w.writerow({k: r.get(k, "" if k in BLANK_WHEN_MISSING else 0) for k in CSV_FIELDS})
    (out / "table.md").write_text(table_markdown(records, spec))
    plot(records, spec, out)


def _groups(records: list[dict], spec: BenchSpec):
    for n in spec.robots:
        for p in spec.planners:
            rs = [r for r in records if r["planner"] == p and r["robots"] == n]
            if rs:
                yield p, n, rs


def _describe_link(link: dict) -> str:
    on = {k: v for k, v in link.items() if v not in (None, 0, 0.0)}
    return ", ".join(f"{k}={v}" for k, v in on.items()) or "ideal"


def table_markdown(records: list[dict], spec: BenchSpec) -> str:
    mb = 1e6
    # the header says what the episodes were run with (from their own settings)
    sets = [r["settings"] for r in records if "settings" in r]
    theta = sorted({st["threshold"] for st in sets}) or [spec.threshold]
    steps = sorted({st["max_steps"] for st in sets}) or [spec.max_steps]
    links = sorted({_describe_link(st["link"]) for st in sets}) or [_describe_link(spec.link.describe())]
    n_maps = len({r["map"] for r in records})
    lines = [
        f"theta = {' / '.join(map(str, theta))}, max {' / '.join(map(str, steps))} steps, link: {'; '.join(links)}, "
        f"{n_maps} maps; D = worst robot's travel "
        "distance; UV/DV = that robot's upload/download in MB (raw msgpack bytes; z = map payloads zlib-compressed); "
        "T = planning time per robot per step; D_oracle = worst robot's route of a plan made on the known true map "
        "(viewpoint cover, min-max OR-tools routes, local search; agent.oracle): a reference, an upper bound on "
        "the best D a planner knowing the map could reach; D / oracle = mean over maps of D / D_oracle.",
        "",
        "| planner | N | success | explorable / free | D (m) | D 95% CI (m) | D_oracle (m) | D / oracle | UV (MB) | DV (MB) | UV z (MB) | "
        "DV z (MB) | T (ms) | paper D (m) | paper UV / DV (MB) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for p, n, rs in _groups(records, spec):
        D = np.array([r["D_m"] for r in rs])
        def m(key: str, rs: list[dict] = rs) -> str:
            return f"{np.mean([r[key] for r in rs]) / mb:.4g}"
        paper = PAPER.get((p, n))
        pd = f"{paper['D'][0]} +- {paper['D'][1]} ({PAPER_NAMES[p]})" if paper else "-"
        pb = f"{paper['UV']} / {paper['DV']}" if paper else "-"
        T = np.mean([r["T_ms"] for r in rs])
        succ = np.mean([r["success"] for r in rs]) * 100
        name = f"{p} [{spec.message_ablation} messages]" if spec.message_ablation and p in LEARNED else p
        name += f" [{spec.message_format}]" if format_of(p, spec.message_format) != "f32" else ""
        name += f" [send {spec.send_policy}]" if spec.send_policy != "always" and p in LEARNED else ""
        half = mean_ci(D)[1] if len(D) > 1 else float("nan")  # launch.stats: the one interval method
        dor = [r["D_oracle_m"] for r in rs if r.get("D_oracle_m") is not None]
        ratio = [r["D_over_oracle"] for r in rs if r.get("D_over_oracle") is not None]
        dor_s = f"{np.mean(dor):.1f}" if dor else "-"
        ratio_s = f"{np.mean(ratio):.2f}" if ratio else "-"
        ex = [r["explorable_area_m2"] / r["free_area_m2"] for r in rs if r.get("free_area_m2")]
        ex_s = f"{np.mean(ex) * 100:.1f}%" if ex else "-"
        lines.append(f"| {name} | {n} | {succ:.0f}% | {ex_s} | {D.mean():.1f} +- {D.std():.1f} | {D.mean() - half:.1f} - "
                     f"{D.mean() + half:.1f} | {dor_s} | {ratio_s} | {m('UV_bytes')} | {m('DV_bytes')} | "
                     f"{m('UV_z_bytes')} | {m('DV_z_bytes')} | {T:.2f} | {pd} | {pb} |")
    if not spec.paper_maps:
        lines += ["", "Paper numbers are from its 100 test maps; these maps differ, compare trends, not digits."]
    else:
        lines += ["", "Paper numbers are from its 100 test maps; these maps are not them: compare trends, not digits."]
    lines += ["", "The paper's UV / DV column is its own accounting, about 1000x ours: 5.7 MB of 256-byte messages "
              "would be 22,000 messages from one robot in at most 128 steps, so it cannot be the raw bytes of the "
              "messages it describes. Compare our UV / DV columns with each other (they are the encoded bytes a "
              "radio would carry), and the paper's D with ours."]
    return "\n".join(lines) + "\n"


def plot(records: list[dict], spec: BenchSpec, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(_groups(records, spec))
    labels = [f"{p}\nN={n}" for p, n, _ in groups]
    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(groups)), 4))
    ax.boxplot([[r["D_m"] for r in rs] for _, _, rs in groups])
    ax.set_xticks(range(1, len(labels) + 1), labels)
    ax.set_ylabel("D: worst robot's distance (m)")
    ax.set_title(f"travel distance to theta = {spec.threshold}")
    fig.tight_layout()
    fig.savefig(out / "distance.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(groups)), 4))
    x = np.arange(len(groups))
    for off, key, name in ((-0.3, "UV_bytes", "upload"), (-0.1, "DV_bytes", "download"),
                           (0.1, "UV_z_bytes", "upload (zlib)"), (0.3, "DV_z_bytes", "download (zlib)")):
        ax.bar(x + off, [max(np.mean([r[key] for r in rs]), 1) for _, _, rs in groups], 0.2, label=name)
    ax.set_yscale("log")
    ax.set_xticks(x, labels)
    ax.set_ylabel("bytes per episode (worst robot)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "bytes.png", dpi=110)
    plt.close(fig)


def list_maps(folder: Path, count: int | None) -> list[str]:
    from world.maps import MapError, map_files

    try:
        files = map_files(folder)
    except MapError as exc:
        raise BenchError(str(exc)) from None
    return [str(p) for p in (files[:count] if count else files)]
