"""Imitation warm start: behaviour cloning of the map-sharing mTSP expert (or of a teacher policy
run as learned-global on the union map, ``teacher``), then DAgger.

Read top to bottom: (1) rollouts on Ray actors (``agent.training.common.RolloutPool``) produce
team-step samples (every robot's own-belief observation and the expert's label); iteration 0 is
driven by the expert (pure BC data), later iterations by the student with probability 1 - beta
(DAgger), always labelled by the expert; (2) the learner trains on the aggregate with
cross-entropy; messages are recomputed from the team mates' observations in the same team step, so
gradients flow through them into the senders (``detach_messages`` cuts that, as the original code
did); random link drops during training teach the receiver to cope with loss; (3) each iteration is
evaluated greedily on fixed maps and the best policy is saved. Everything is checkpointed and
resumes.
"""

from __future__ import annotations

import csv
import json
import shutil
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from agent.graph import POS_SCALE_M, team_positions
from agent.training.config import ImitationConfig  # noqa: F401  (re-exported: the run's settings)
from agent.inference import export_npz, file_sha256, limit_blas_threads
from agent.training.metrics import append_metrics_row
from agent.checkpoint import read_checkpoint, save_policy, save_whole
from agent.training.common import RolloutPool, training_map
from agent.training.resume import check_same_run, with_resolved_maps
from agent.networks import (NetConfig, PolicyNet, collate, fake_quantise, sent_vectors, team_messages,
                            where_heard)


# settings a resumed run must share with the run it resumes (``agent.training.resume``): they decide
# what its data holds (maps, team sizes, episode length, seeds) and what its loss is (auxiliary and
# soft-label weights, training-time message loss and format, averaging, batch size, the network);
# the expert is pinned apart (``ImitationTrainer._pin_teacher``)
# (``prior_data`` may change: earlier runs' shards join the aggregate like more DAgger data, and each
# metrics row counts the team steps trained on)
FIXED_ON_RESUME = ("maps", "robots", "robots_max", "max_steps", "seed", "intent_weight", "intent_ahead",
                   "coverage_weight", "soft_weight", "link_drop", "message_format", "detach_messages", "ema",
                   "batch_teams", "net")


# the weighted losses beside the imitation loss: the metrics column ``batch_loss`` reports each in
# ``stats`` -> the setting that weighs it (a column appears when its weight is > 0)
AUX_LOSSES = {"coverage_bce": "coverage_weight", "soft_ce": "soft_weight", "intent_mse": "intent_weight"}


# ------------------------------------------------------------------------------ rollouts
def intent_key(cfg: ImitationConfig) -> str:
    """The sample entry the intent loss reads: the expert's target ("intent"), or where the sender
    stands k steps on ("intent_ahead_k"); shards without that entry add no intent loss."""
    return f"intent_ahead_{cfg.intent_ahead}" if cfg.intent_ahead > 0 else "intent"


def offsets_ahead(where: list[np.ndarray], k: int) -> list[np.ndarray]:
    """Hindsight intents: ``where[t]`` (n, 2) holds the team's positions (m) at decision t, the last
    entry where the episode ended. Returns, per decision t, each robot's offset (n, 2) from where it
    stood then to where it stood k decisions later (or at the end), / POS_SCALE_M.

    Why: a message is heard one step after it was computed, beside its sender's new position, so a
    target one move ahead (the teacher's next node) says what the position already shows; where the
    sender will be k steps on is what a receiver cannot see and needs to keep out of its way. Under
    DAgger that is the path the team actually took: mostly the student's sampled actions."""
    last = len(where) - 1
    return [((where[min(t + k, last)] - where[t]) / POS_SCALE_M).astype(np.float32) for t in range(last)]


def rollout(net: PolicyNet | None, cfg: ImitationConfig, map_index: int, seed: int, beta: float,
            label: bool = True, n_robots: int | None = None) -> tuple[list[dict], dict]:
    """One episode. With probability beta per step the expert's action is executed, else the
    student's (a sampled action). Returns (team-step samples, episode summary)."""
    from agent.episode import Episode, EpisodeConfig
    from agent.expert import PolicyTeacher, TeamExpert
    from agent.planners.greedy import GreedyPlanner
    from agent.planners.learned import LearnedPlanner, shared_policy
    from world.world import WorldConfig

    gmap = training_map(cfg.maps, map_index)
    rng = np.random.default_rng(seed)
    # without a student the expert drives and the robots' planners only send positions
    factory = (lambda i: LearnedPlanner(net, sample=label, message_format=cfg.message_format)) if net is not None else (lambda i: GreedyPlanner())
    n = n_robots or cfg.robots
    ep = Episode(gmap, factory, EpisodeConfig(n_robots=n, seed=seed, world=WorldConfig(max_steps=cfg.max_steps)))
    expert = None
    if label and cfg.teacher:
        expert = PolicyTeacher(ep.world.lattice, ep.world.config.utility_radius_m, shared_policy(cfg.teacher))
    elif label:
        expert = TeamExpert(ep.world.lattice, ep.world.config.utility_radius_m)
    samples: list[dict] = []
    prev: dict[int, tuple] = {}
    where: list[np.ndarray] = []  # the team's positions at each recorded decision (hindsight intents)
    alive_at: list[list[int]] = []  # the robots of each recorded decision (their order in its sample)

    def choose(ep, obs, latest) -> dict[int, int]:
        """Record the step (the observations the messages were computed from, the expert's labels)
        and let the expert drive with probability beta; otherwise the student decides."""
        if expert is None:
            return {}
        alive = sorted(obs)
        alive_at.append(alive)
        expert.absorb([ep.robots[i].belief.grid for i in alive])
        labels = expert.labels({i: ep.world.nodes[i] for i in alive}, obs)
        xy = ep.world.node_xy
        intent = [((xy[expert.last_targets[i]] - xy[ep.world.nodes[i]]) / POS_SCALE_M).astype(np.float32)
                  if i in expert.last_targets else np.full(2, np.nan, np.float32) for i in alive]
        samples.append({"feats": [obs[i].features for i in alive],
                        "neigh": [obs[i].neighbours.astype(np.int16) for i in alive],
                        "current": [obs[i].current for i in alive], "label": [labels[i] for i in alive],
                        "intent": intent,
                        # privileged: which of the robot's nodes still hold utility for the team
                        "team_util": [expert.team_has_utility(obs[i].node_ids) for i in alive],
                        # a teacher's probabilities over the robot's slots (None: the mTSP expert, or no choice)
                        "soft": [expert.last_soft.get(i) for i in alive],
                        # what each robot's message this step was computed from: its last decision's
                        # observation (None before its first decision: it sent no vector)
                        "msg": [prev.get(i) for i in alive]})
        prev.update({i: (obs[i].features, obs[i].neighbours.astype(np.int16), obs[i].current) for i in alive})
        if cfg.intent_ahead > 0:
            where.append(xy[list(ep.world.nodes)])
        if net is not None and rng.random() >= beta:
            return {}
        return {i: int(obs[i].node_ids[obs[i].action_nodes()[labels[i]]]) for i in alive}

    s = ep.run(choose=choose)
    if cfg.intent_ahead > 0 and samples:
        where.append(ep.world.node_xy[list(ep.world.nodes)])
        entry = intent_key(cfg)
        for sample, ahead, alive in zip(samples, offsets_ahead(where, cfg.intent_ahead), alive_at, strict=True):
            sample[entry] = [ahead[i] for i in alive]
    return samples, {"success": s["success"], "D": s["distance_max_m"], "steps": s["steps"], "map": map_index,
                     "explored": s["explored_rate"], "robots": n}


class RolloutWorker:
    """A Ray actor (or a local object) holding its own copy of the policy."""

    def __init__(self, cfg_dict: dict):
        torch.set_num_threads(1)  # a worker's process runs rollouts only: one thread for torch and BLAS
        limit_blas_threads()
        self.cfg = ImitationConfig(**cfg_dict)
        self.net = PolicyNet(NetConfig(**self.cfg.net))
        self.net.eval()

    def set_weights(self, state: dict) -> None:
        self.net.load_state_dict(state)

    def collect(self, jobs: list[tuple], use_student: bool) -> list[tuple[list[dict], dict]]:
        """jobs: (map index, seed, beta, label[, robots])."""
        net = self.net if use_student else None
        return [rollout(net, self.cfg, *job) for job in jobs]


# ------------------------------------------------------------------------------ learner
def team_logp(net: PolicyNet, teams: list[dict], detach: bool, keep_p: float | None,
              rng: np.random.Generator | None, message_format: str = "f32",
              with_context: bool = False, zero_messages: bool = False, zero_offsets: bool = False):
    """Log-probabilities of every robot of a batch of team steps, each robot hearing its team
    mates' messages recomputed from the observations they were computed from in deployment (each
    sender's previous decision; each link kept with probability ``keep_p``; None = all kept, 0 =
    all lost), and the expert labels. Gradients flow through the messages into the senders; with a
    quantised ``message_format`` receivers hear the decoded vectors (straight-through gradient);
    ``zero_messages`` hears every vector as zeros (the message ablation), ``zero_offsets`` every
    sender as if it stood where the receiver does (a probe of what positions carry). ``with_context`` also
    returns what the auxiliary losses read: the messages sent, the node states and team contexts."""
    items, team_ids, labels, sources = [], [], [], []
    for t, s in enumerate(teams):
        msgs = s.get("msg") or [(f, nb, c) for f, nb, c in zip(s["feats"], s["neigh"], s["current"])]  # old data
        for f, nb, c, y, m in zip(s["feats"], s["neigh"], s["current"], s["label"], msgs):
            items.append((f, nb.astype(np.int64), c))
            team_ids.append(t)
            labels.append(y)
            sources.append(None if m is None else (m[0], m[1].astype(np.int64), m[2]))
    dev = next(net.parameters()).device
    g = collate(items).to(dev)
    h, mu = net.encode(g)
    b = len(items)
    sent, keep = sent_vectors(net, sources, dev)
    sent = fake_quantise(sent, message_format)
    if zero_messages:  # the deployed --message-ablation zero: links and the null message stay
        sent = torch.zeros_like(sent)
    if keep_p is not None and keep_p < 1:
        drop = torch.from_numpy(rng.random((b, b)) < keep_p) if keep_p > 0 else torch.zeros(b, b, dtype=torch.bool)
        keep &= drop.to(dev)
    keep, pos = where_heard(net, [s["feats"] for s in teams], keep)
    if zero_offsets and pos is not None:
        pos = torch.zeros_like(pos)
    rec, mask, rel = team_messages(sent.detach() if detach else sent, torch.tensor(team_ids, device=dev), keep, pos)
    logp, f_co = net.decide(g, h, mu, rec, mask, rel, return_context=True)
    y = torch.tensor(labels, device=dev)
    if with_context:
        return logp, y, mu, h, f_co
    return logp, y


def size_bucketed_batches(sizes: np.ndarray, batch: int, rng: np.random.Generator, chunk: int = 50) -> list[np.ndarray]:
    """One epoch of batches of team-step indices (each index at most once, the last partial batch
    left out), of similar graph sizes: a random permutation is cut into chunks of ``chunk``
    batches, each chunk sorted by ``sizes`` (a team step's largest graph) and cut into batches, and
    the batches shuffled. A batch is padded to its largest graph, and a DAgger episode's graphs grow
    from ~10 to ~250 nodes: random batches of 16 team steps pad to 2.3x the real nodes (4.2x the
    attention's n x n), these to 1.3x (1.6x), and train 2.2-2.4x the samples per second (measured on
    the 2-core CPU machine, tools/bench_networks.py --bucketing)."""
    order = rng.permutation(len(sizes))
    batches = []
    for c in range(0, len(order), chunk * batch):
        part = order[c:c + chunk * batch]
        part = part[np.argsort(sizes[part], kind="stable")]
        batches += [part[k:k + batch] for k in range(0, len(part) - batch + 1, batch)]
    rng.shuffle(batches)
    return batches


def coverage_targets(teams: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The coverage head's scored nodes and targets: (robot index in the batch, node index, does
    utility remain for the team) for every node where the robot itself still sees utility (the only
    ones where its team mates' coverage can differ from its own), in the team steps that carry the
    privileged target (older data does not). None when there are none."""
    b_idx, n_idx, y = [], [], []
    k = 0
    for t in teams:
        for j, f in enumerate(t["feats"]):
            if "team_util" in t:
                own = np.flatnonzero(f[:, 2] > 0)
                b_idx.append(np.full(len(own), k))
                n_idx.append(own)
                y.append(t["team_util"][j][own])
            k += 1
    if not b_idx or not sum(map(len, y)):
        return None
    return np.concatenate(b_idx), np.concatenate(n_idx), np.concatenate(y).astype(np.float32)


def coverage_loss(net: PolicyNet, teams: list[dict], h: torch.Tensor, f_co: torch.Tensor) -> torch.Tensor | None:
    """Binary cross-entropy of the coverage head on ``coverage_targets`` (None when there are none)."""
    scored = coverage_targets(teams)
    if scored is None:
        return None
    b_idx, n_idx, y = (torch.from_numpy(a).to(h.device) for a in scored)
    logits = net.coverage_logits(h[b_idx, n_idx][:, None], f_co[b_idx]).squeeze(1)  # only the nodes scored
    return F.binary_cross_entropy_with_logits(logits, y)


def soft_targets(teams: list[dict], width: int) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The teacher's soft labels of a batch: (robot rows in the batch, (rows, width) probabilities,
    zero on padded slots); None when no robot of the batch has one (mTSP or older data)."""
    rows, out = [], []
    r = 0
    for t in teams:
        for q in t.get("soft") or [None] * len(t["label"]):
            if q is not None:
                row = np.zeros(width, np.float32)
                row[:len(q)] = q
                rows.append(r)
                out.append(row)
            r += 1
    if not rows:
        return None
    return torch.tensor(rows), torch.from_numpy(np.stack(out))


def batch_loss(net: PolicyNet, teams: list[dict], detach: bool, link_drop: float, rng: np.random.Generator,
               intent_weight: float = 0.0, message_format: str = "f32",
               coverage_weight: float = 0.0, stats: dict | None = None,
               soft_weight: float = 0.0, intent_entry: str = "intent") -> tuple[torch.Tensor, float]:
    """The imitation loss of a batch of team steps (cross-entropy on the expert's labels, plus the
    weighted soft-label and auxiliary losses) and the expert agreement; ``stats`` receives the
    soft-label and auxiliary losses. The intent loss reads each sample's ``intent_entry``
    (``intent_key(cfg)``); team steps without it add none."""
    logp, y, mu, h, f_co = team_logp(net, teams, detach, 1.0 - link_drop, rng, message_format=message_format,
                                     with_context=True)
    loss = F.nll_loss(logp, y)
    if soft_weight > 0:
        soft = soft_targets(teams, logp.shape[1])
        if soft is not None:
            rows, q = soft
            q = q.to(logp.device)
            ce = -torch.where(q > 0, q * logp[rows], torch.zeros_like(q)).sum(-1).mean()
            loss = loss + soft_weight * ce
            if stats is not None:
                stats["soft_ce"] = ce.item()
    if coverage_weight > 0 and net.coverage is not None:
        cov = coverage_loss(net, teams, h, f_co)
        if cov is not None:
            loss = loss + coverage_weight * cov
            if stats is not None:
                stats["coverage_bce"] = cov.item()
    acc = float((logp.argmax(-1) == y).float().mean())
    if intent_weight > 0 and net.intent is not None and any(intent_entry in t for t in teams):
        nan = np.full(2, np.nan, np.float32)  # a team step without the target (an older shard): no intent loss
        target = torch.from_numpy(np.stack([v for t in teams for v in t.get(intent_entry, [nan] * len(t["label"]))])).to(mu.device)
        ok = ~torch.isnan(target).any(-1)
        if ok.any():
            mse = F.mse_loss(net.intent(mu[ok]), target[ok])
            loss = loss + intent_weight * mse
            if stats is not None:
                stats["intent_mse"] = mse.item()
    return loss, acc


class ImitationTrainer:
    def __init__(self, cfg: ImitationConfig):
        cfg = with_resolved_maps(cfg)
        self.cfg = cfg
        self.out = Path(cfg.out)
        (self.out / "data").mkdir(parents=True, exist_ok=True)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.net = PolicyNet(NetConfig(**cfg.net)).to(cfg.device)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.iteration = 0
        self.best = None  # (success rate, -D)
        self.data: list[dict] = []
        self.t_start = time.time()
        self.wall_before = 0.0
        if cfg.init and not (self.out / "ckpt.pt").exists():
            blob = read_checkpoint(cfg.init)
            missing, unexpected = self.net.load_state_dict(blob["policy"], strict=False)
            if unexpected or any(not k.startswith(("intent.", "coverage.", "msg_pos.", "reader.")) for k in missing):
                raise ValueError(f"{cfg.init}: policy does not fit this network (missing {missing}, unexpected {unexpected})")
        self.ema = {k: v.detach().clone() for k, v in self.net.state_dict().items()} if cfg.ema > 0 else None
        if cfg.soft_weight > 0 and not cfg.teacher:
            raise ValueError("soft_weight > 0 needs a teacher: the mTSP expert has no distribution to imitate")
        self._pin_teacher()
        self._resume()
        self.prior = self._load_prior()
        # the rollout workers get the settings as pinned (the run's own teacher copy)
        self.pool = RolloutPool(RolloutWorker, asdict(self.cfg), self.cfg.workers, self.cfg.ray_address)

    # ---------------------------------------------------------------- state
    def _resume(self) -> None:
        ck = self.out / "ckpt.pt"
        if ck.exists():
            blob = read_checkpoint(ck, "run checkpoint")
            check_same_run(self.out, blob.get("config", {}), self.cfg, FIXED_ON_RESUME)
            self.net.load_state_dict(blob["policy"])
            self.opt.load_state_dict(blob["optimizer"])
            for group in self.opt.param_groups:  # the learning rate given now: loading brings back the saved one
                group["lr"] = self.cfg.lr
            self.iteration = blob["iteration"]
            if self.ema is not None:
                saved = blob.get("ema")  # loaded on the CPU: back to the learner's device
                self.ema = ({k: v.to(self.cfg.device) for k, v in saved.items()} if saved
                            else {k: v.detach().clone() for k, v in self.net.state_dict().items()})
            self.best = tuple(blob["best"]) if blob["best"] else None
            self.wall_before = blob.get("wall_s", 0.0)
            self.rng = np.random.default_rng(self.cfg.seed + 1000 * self.iteration)
            print(f"resumed at iteration {self.iteration}")
        # the shards of finished iterations; one of the iteration cut short (collected, not trained
        # on: it resumes with collecting) is collected again and replaced, never counted twice
        for it in range(self.iteration):
            shard = self.out / "data" / f"iter_{it:03d}.pt"
            if not shard.exists():
                raise FileNotFoundError(f"{shard}: missing; the run folder lost the data of iteration {it}")
            self.data += torch.load(shard, weights_only=False)

    def _pin_teacher(self) -> None:
        """A run's labels come from one expert: the mTSP planner, or a teacher policy the run keeps
        its own copy of (``teacher.pt``, so replacing the file it was given changes nothing). A
        resumed run must name the same expert: another teacher file, a teacher for a run labelled
        by mTSP, or none for a run labelled by a teacher stops with one line (``CheckpointError``).
        Sets ``teacher_sha`` (None: the mTSP expert), what names the expert from then on."""
        from agent.planners import CheckpointError  # a user error: one line from the CLI

        pinned = self.out / "teacher.pt"
        started = (self.out / "ckpt.pt").exists() or any((self.out / "data").glob("iter_*.pt"))
        self.teacher_sha = None
        if not self.cfg.teacher:
            if pinned.exists():
                raise CheckpointError(f"{self.out} was labelled by the teacher {pinned}: pass --teacher {pinned}")
            return
        given = Path(self.cfg.teacher)
        if not pinned.exists():
            if started:
                raise CheckpointError(f"{self.out} was labelled by the mTSP expert: start another --out for --teacher")
            tmp = pinned.with_suffix(".tmp")
            shutil.copy(given, tmp)  # whole or not at all
            tmp.replace(pinned)
        self.teacher_sha = file_sha256(pinned)
        if file_sha256(given) != self.teacher_sha:
            raise CheckpointError(f"--teacher {given} is not the teacher this run was labelled by ({pinned}): "
                                  f"pass --teacher {pinned} or start another --out")
        self.cfg = replace(self.cfg, teacher=str(pinned.resolve()))

    def expert_name(self) -> str:
        """What labelled this run's data (written into the policies it saves)."""
        return f"teacher policy sha256 {self.teacher_sha[:16]}" if self.teacher_sha else "mTSP expert"

    def _load_prior(self) -> int:
        """DAgger aggregates every labelled state it has seen: an earlier run's shards (the same
        observation and label format) join this run's data. Returns the team steps added."""
        before = len(self.data)
        for run in self.cfg.prior_data:
            theirs = Path(run) / "teacher.pt"
            if (file_sha256(theirs) if theirs.exists() else None) != self.teacher_sha:
                from agent.planners import CheckpointError

                raise CheckpointError(f"--prior-data {run}: its labels come from another expert than this run's")
            shards = sorted((Path(run) / "data").glob("iter_*.pt"))
            if not shards:
                raise FileNotFoundError(f"{run}: no data/iter_*.pt shards to aggregate")
            for shard in shards:
                self.data += torch.load(shard, weights_only=False)
        if self.cfg.prior_data:
            print(f"aggregated {len(self.data) - before} team steps from {', '.join(self.cfg.prior_data)}")
        return len(self.data) - before

    def policy_state(self) -> dict:
        """The weights that act: the running average when ``ema`` is set (a DAgger iterate trained
        with small batches swings from map to map; an average with decay 0.995 weighs roughly the
        last few hundred updates, and the starting weights fade as decay ** updates: no bias
        correction, so use it to fine-tune, not from random weights), else the trained ones."""
        src = self.ema if self.ema is not None else self.net.state_dict()
        return {k: v.detach().cpu().clone() for k, v in src.items()}

    def _update_ema(self) -> None:
        if self.ema is None:
            return
        with torch.no_grad():
            for k, v in self.net.state_dict().items():
                if v.dtype.is_floating_point:
                    self.ema[k].mul_(self.cfg.ema).add_(v, alpha=1 - self.cfg.ema)
                else:
                    self.ema[k].copy_(v)

    def _save(self) -> None:
        save_whole({"policy": self.net.state_dict(), "optimizer": self.opt.state_dict(), "iteration": self.iteration,
                    "best": self.best, "config": asdict(self.cfg), "ema": self.ema, "net_config": self.cfg.net,
                    "wall_s": self.wall_before + time.time() - self.t_start}, self.out / "ckpt.pt")

    def _map(self, jobs: list, use_student: bool) -> list:
        """The jobs' rollouts with the acting weights (on the CPU, where rollouts run)."""
        self.pool.set_weights(self.policy_state())
        return self.pool.map(jobs, use_student, desc="rollouts")

    # ---------------------------------------------------------------- loop
    def collect(self, it: int) -> dict:
        n = self.cfg.episodes_per_iter[min(it, len(self.cfg.episodes_per_iter) - 1)]
        beta = self.cfg.betas[min(it, len(self.cfg.betas) - 1)]
        base = 100_000 * (it + 1) + self.cfg.seed
        lo, hi = self.cfg.robots, self.cfg.robots_max or self.cfg.robots
        jobs = [(int(self.rng.integers(0, 1 << 30)), base + k, beta, True, int(self.rng.integers(lo, hi + 1)))
                for k in range(n)]
        t0 = time.time()
        results = self._map(jobs, use_student=it > 0 or bool(self.cfg.init))
        new = [s for samples, _ in results for s in samples]
        shard = self.out / "data" / f"iter_{it:03d}.pt"
        save_whole(new, shard)  # a run killed while writing resumes by collecting this iteration again
        self.data += new
        eps = [r for _, r in results]
        # team steps whose positions do not read back (stale views): trained without messages
        unplaced = sum(team_positions(s["feats"]) is None for s in new) / max(len(new), 1)
        return {"collect_s": time.time() - t0, "new_team_steps": len(new), "beta": beta, "unplaced": unplaced,
                "rollout_success": float(np.mean([e["success"] for e in eps])),
                "env_steps_per_s": sum(e["steps"] * e["robots"] for e in eps) / max(time.time() - t0, 1e-9),
                "team_steps_per_s": len(new) / max(time.time() - t0, 1e-9)}

    def train_epochs(self) -> dict:
        self.net.train()
        losses, accs, t0, n = [], [], time.time(), 0
        aux: dict[str, list[float]] = {k: [] for k, weight in AUX_LOSSES.items() if getattr(self.cfg, weight) > 0}
        entry = intent_key(self.cfg)
        bt = self.cfg.batch_teams
        per_epoch = len(self.data) // bt
        total = per_epoch * self.cfg.epochs_per_iter
        if self.cfg.batches_per_iter:
            total = min(total, self.cfg.batches_per_iter)
        bar = tqdm(total=total, desc="train", unit="batch", leave=False)
        sizes = np.array([max(len(f) for f in t["feats"]) for t in self.data])
        while len(losses) < total:
            for batch in size_bucketed_batches(sizes, bt, self.rng)[: total - len(losses)]:
                stats: dict = {}
                loss, acc = batch_loss(self.net, [self.data[j] for j in batch], self.cfg.detach_messages,
                                       self.cfg.link_drop, self.rng, self.cfg.intent_weight,
                                       self.cfg.message_format, self.cfg.coverage_weight, stats,
                                       soft_weight=self.cfg.soft_weight, intent_entry=entry)
                for k, values in aux.items():
                    if k in stats:
                        values.append(stats[k])
                self.opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.net.parameters(), 1.0)
                self.opt.step()
                self._update_ema()
                losses.append(loss.item())
                accs.append(acc)
                n += sum(len(self.data[j]["label"]) for j in batch)
                bar.update()
        bar.close()
        self.net.eval()
        dt = time.time() - t0
        return {"loss": float(np.mean(losses[-200:])) if losses else float("nan"),
                "accuracy": float(np.mean(accs[-200:])) if accs else float("nan"),
                **{k: float(np.mean(v[-200:])) if v else float("nan") for k, v in aux.items()},
                "train_s": dt, "samples_per_s": n / max(dt, 1e-9), "updates_per_s": len(losses) / max(dt, 1e-9)}

    def evaluate(self) -> dict:
        """Greedy episodes on held-out generated maps (seeds 8000+, never trained on), at the team
        sizes trained for (both ends of a mixed range)."""
        sizes = sorted({self.cfg.robots, self.cfg.robots_max or self.cfg.robots} | ({4, 8} if self.cfg.robots_max else set()))
        sizes = [n for n in sizes if self.cfg.robots <= n <= (self.cfg.robots_max or self.cfg.robots)]
        jobs = [(-(8000 + k), 7 + k, 0.0, False, n) for n in sizes for k in range(self.cfg.eval_maps)]
        res = [r for _, r in self._map(jobs, use_student=True)]
        return {"eval_success": float(np.mean([r["success"] for r in res])),
                "eval_explored": float(np.mean([r["explored"] for r in res])),
                "eval_D": float(np.mean([r["D"] for r in res]))}

    def run(self) -> None:
        metrics_path = self.out / "metrics.csv"
        while self.iteration < self.cfg.iterations:
            it = self.iteration
            row = {"iteration": it}
            row |= self.collect(it)
            row |= self.train_epochs()
            row |= self.evaluate()
            row["team_steps_total"] = len(self.data)
            if self.prior:
                row["team_steps_own"] = len(self.data) - self.prior
            row["wall_s"] = round(self.wall_before + time.time() - self.t_start, 1)
            score = (row["eval_success"], round(row["eval_explored"], 2), -row["eval_D"])
            improved = self.best is None or score > self.best
            if improved:
                self.best = score
                save_policy(self.out / "best.pt", self.policy_state(), self.cfg.net,
                            {"method": f"BC+DAgger from the {self.expert_name()}"
                                       + (f", soft labels W={self.cfg.soft_weight}" if self.cfg.soft_weight > 0 else ""),
                             "iteration": it, "team_steps": len(self.data), "wall_s": row["wall_s"],
                             "eval": {k: row[k] for k in ("eval_success", "eval_explored", "eval_D")}})
                if self.cfg.ship_to:
                    shutil.copy(self.out / "best.pt", self.cfg.ship_to)
                    export_npz(Path(self.cfg.ship_to))  # the NumPy weights planners load without torch
            snap = self.out / "policies"
            snap.mkdir(exist_ok=True)
            save_policy(snap / f"iter_{it:03d}.pt", self.policy_state(), self.cfg.net,  # every iteration: selection
                        {"iteration": it, "team_steps": len(self.data), "wall_s": row["wall_s"]})  # on held-out maps after
            self.iteration += 1
            self._save()
            append_metrics_row(metrics_path, row)  # a run resumed with other flags keeps its file's columns
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
            plot_curve(metrics_path, self.out / "curve.png")
        self.pool.close()  # the rollout actors, and Ray when the pool started it


def plot_curve(metrics_csv: Path, out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(metrics_csv)))
    it = [int(r["iteration"]) for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    ax[0].plot(it, [float(r["loss"]) for r in rows], "o-", label="loss")
    ax[0].plot(it, [float(r["accuracy"]) for r in rows], "s-", label="expert agreement")
    ax[0].set_xlabel("DAgger iteration")
    ax[0].legend()
    ax[1].plot(it, [float(r["eval_D"]) for r in rows], "o-", label="eval D (m)")
    ax2 = ax[1].twinx()
    ax2.plot(it, [float(r["eval_success"]) for r in rows], "s--", color="tab:green", label="eval success")
    ax[1].set_xlabel("DAgger iteration")
    ax[1].set_ylabel("D (m)")
    ax2.set_ylabel("success rate")
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
