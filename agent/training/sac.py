"""Discrete soft actor-critic with a privileged critic (DESIGN.md s.3), fine-tuning the policy.

Actor: the communicating policy on each robot's own-belief graph (parameter sharing across
robots; messages recomputed from the team mates' stored observations, so the actor's gradient
reaches the message layer). Critics: two Q-networks and their targets on the ground-truth graph
(the same lattice built on the true map, utility = unexplored true free area), no communication.
Temperature alpha is learned towards a target entropy. Rewards are the paper's (agent.reward).
Rollouts run on Ray actors with the latest weights (``agent.training.common.RolloutPool``); the
learner samples team transitions.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from agent.checkpoint import read_checkpoint, save_policy, save_whole
from agent.inference import limit_blas_threads
from agent.networks import (GraphBatch, NetConfig, PolicyNet, QNet, collate, sent_vectors, team_messages,
                            where_heard)
from agent.training.common import RolloutPool, training_map
from agent.training.metrics import append_metrics_row
from agent.training.resume import check_same_run, with_resolved_maps
from agent.training.config import SACConfig  # noqa: F401  (re-exported: the run's settings)

UPDATE_STATS = ("loss_q", "loss_pi", "alpha", "entropy")  # what SACLearner.update returns: metrics.csv columns
TRUTH_UTILITY_DIVISOR = 10.0  # truth utilities are visible-cell counts (hundreds): 30 x 10 keeps them O(1)


# settings a resumed run must share with the run it resumes (``agent.training.resume``): what its
# episodes are (maps, team size, length, seed) and what its updates optimise (discount, target averaging,
# replay size, entropy target, batch size, message gradients); learning rates, the critic warm-up
# and the number of updates are schedule and may change; the network is the checkpoint's own
FIXED_ON_RESUME = ("maps", "robots", "seed", "max_steps", "gamma", "tau", "replay", "target_entropy_ratio",
                   "batch_teams", "detach_messages", "critic_from_actor")


# ------------------------------------------------------------------------------ data
def truth_graph(world):
    """The ground-truth graph as an InformativeGraph (built once per episode; see truth_item)."""
    from agent.graph import InformativeGraph

    t = world.truth
    return InformativeGraph.from_arrays(world.lattice, t.node_free, t.edges, np.zeros(world.lattice.n_nodes),
                                        world.config.utility_radius_m)


def truth_item(g, world, robot: int, student_action_nodes: np.ndarray) -> tuple:
    """The critic's view of robot ``robot`` on the ground-truth graph ``g`` (its utility set for
    this step): (features, neighbours, current) plus the truth indices of the student's action slots."""
    others = {j: world.nodes[j] for j in range(world.n_robots) if j != robot and world.alive[j]}
    obs = g.observe(robot, world.step_count, world.nodes[robot], others)
    index = {int(n): k for k, n in enumerate(obs.node_ids) if n >= 0}
    slots = np.array([index.get(int(n), obs.current) for n in student_action_nodes], np.int64)
    return obs.features, obs.neighbours.astype(np.int16), obs.current, slots


def collate_truth(items: list[tuple], n_slots: int) -> GraphBatch:
    g = collate([(f, nb.astype(np.int64), c) for f, nb, c, _ in items])
    slots = torch.zeros(len(items), n_slots, dtype=torch.long)
    mask = torch.zeros(len(items), n_slots, dtype=torch.bool)
    for k, (_, _, _, s) in enumerate(items):
        slots[k, : len(s)] = torch.from_numpy(np.array(s, np.int64))
        mask[k, : len(s)] = True
    g.slots, g.slot_mask = slots, mask
    return g


def sac_rollout(net: PolicyNet, cfg: SACConfig, map_index: int, seed: int) -> tuple[list[dict], dict]:
    """One episode with the sampling policy; returns team transitions and a summary."""
    from agent.episode import Episode, EpisodeConfig
    from agent.planners.learned import LearnedPlanner
    from agent.reward import RewardConfig, TeamReward
    from world.world import WorldConfig

    gmap = training_map(cfg.maps, map_index)
    ep = Episode(gmap, lambda i: LearnedPlanner(net, sample=True),
                 EpisodeConfig(n_robots=cfg.robots, seed=seed, world=WorldConfig(max_steps=cfg.max_steps)))
    w = ep.world
    reward = TeamReward(RewardConfig(), cfg.robots)
    tg = truth_graph(w)
    out: list[dict] = []
    pending: dict | None = None
    step: dict = {}

    def choose(ep, obs, latest) -> dict[int, int]:
        """The student decides (sampling); the step's student and critic views are recorded."""
        util = reward.before_move(w)  # once per step, for the critic's graph and for r_o
        tg.utility = util / TRUTH_UTILITY_DIVISOR
        s_items, t_items, actions, targets = [], [], [], {}
        for i in sorted(obs):
            r, o = ep.robots[i], obs[i]
            node = r.decide(latest[i])
            acts = o.action_nodes()
            s_items.append((o.features, o.neighbours.astype(np.int16), o.current))
            t_items.append(truth_item(tg, w, i, o.node_ids[acts]))
            actions.append(int(np.flatnonzero(o.node_ids[acts] == node)[0]))
            targets[i] = node
        if pending is not None:  # the previous transition's next state is this state
            pending["next_student"], pending["next_truth"] = s_items, t_items
            out.append(pending)
        step.update(student=s_items, truth=t_items, action=actions, alive=sorted(obs),
                    by_robot=dict(zip(sorted(obs), s_items)))
        return targets

    prev_student: dict | None = None  # robot -> what this step's message was computed from (last decision)
    while not ep.done:
        rec = ep.step(choose)
        rew = reward.after_move(w, rec)
        pending = {"student": step["student"], "truth": step["truth"], "action": step["action"],
                   "reward": [float(rew[i]) for i in step["alive"]], "done": bool(w.done),
                   # per robot (in this step's order): the observation its message came from, or None
                   "msg_student": [prev_student.get(i) for i in step["alive"]] if prev_student else None}
        prev_student = step["by_robot"]
    if pending is not None:
        pending["next_student"], pending["next_truth"] = pending["student"], pending["truth"]
        out.append(pending)
    s = ep.summary()
    return out, {"success": s["success"], "D": s["distance_max_m"], "steps": s["steps"],
                 "return": float(sum(np.mean(t["reward"]) for t in out))}


class ReplayShards:
    """The replay buffer on disk as one shard per round (``shard_K_LEN.pt``): a round appends its
    own transitions, and shards wholly outside the buffer's window are deleted, so resuming reads
    the window back and no round rewrites the whole buffer."""

    def __init__(self, folder: Path, capacity: int):
        self.folder, self.capacity = folder, capacity
        folder.mkdir(parents=True, exist_ok=True)

    def _files(self) -> list[tuple[int, int, Path]]:
        out = []
        for f in self.folder.glob("shard_*_*.pt"):
            _, k, n = f.stem.split("_")
            out.append((int(k), int(n), f))
        return sorted(out)

    def load(self) -> list[dict]:
        data: list[dict] = []
        for _, _, f in self._files():
            data += torch.load(f, weights_only=False)
        return data[-self.capacity:]

    def append(self, transitions: list[dict]) -> None:
        files = self._files()
        k = files[-1][0] + 1 if files else 0
        final = self.folder / f"shard_{k:06d}_{len(transitions)}.pt"
        save_whole(transitions, final)
        kept = 0
        for _, n, f in reversed(self._files()):  # newest first: keep shards until the window is covered
            if kept >= self.capacity:
                f.unlink()
            kept += n


class SACWorker:
    def __init__(self, cfg_dict: dict):
        torch.set_num_threads(1)  # a worker's process runs rollouts only: one thread for torch and BLAS
        limit_blas_threads()
        self.cfg = SACConfig(**cfg_dict)
        self.net = PolicyNet(NetConfig(**self.cfg.net)).eval()

    def set_weights(self, state: dict) -> None:
        self.net.load_state_dict(state)

    def collect(self, jobs: list[tuple[int, int]]) -> list[tuple[list[dict], dict]]:
        return [sac_rollout(self.net, self.cfg, m, s) for m, s in jobs]


# ------------------------------------------------------------------------------ learner
class SACLearner:
    def __init__(self, cfg: SACConfig):
        self.cfg = cfg
        c = NetConfig(**cfg.net)
        self.actor = PolicyNet(c)
        if cfg.init:
            blob = read_checkpoint(cfg.init)
            self.actor.load_state_dict(blob["policy"])
        self.q1, self.q2 = QNet(c), QNet(c)
        if cfg.init and cfg.critic_from_actor:
            # the critic reads the ground-truth graph, the actor its belief graph: the same five node
            # features on the same lattice, so the actor's encoder is a better start than random
            # weights (80 updates from random critics made the v5 policy worse, runs/sac5)
            for q in (self.q1, self.q2):
                q.encoder.load_state_dict(self.actor.encoder.state_dict())
                q.state_dec.load_state_dict(self.actor.state_dec.state_dict())
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.log_alpha = torch.tensor(float(np.log(cfg.init_alpha)), requires_grad=True)
        self.lrs = {"opt_actor": cfg.lr, "opt_q": cfg.lr if cfg.critic_lr is None else cfg.critic_lr,
                    "opt_alpha": cfg.lr * 10}
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=self.lrs["opt_actor"])
        self.opt_q = torch.optim.Adam(list(self.q1.parameters()) + list(self.q2.parameters()), lr=self.lrs["opt_q"])
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=self.lrs["opt_alpha"])

    def _batch(self, teams: list[dict], which: str):
        """Student graphs, critic graphs, team ids, and the observations each robot's received
        message was computed from (deployment: the sender's previous decision; None: no vector)."""
        s_items, t_items, team, msgs = [], [], [], []
        for k, tr in enumerate(teams):
            key_s, key_t = ("student", "truth") if which == "now" else ("next_student", "next_truth")
            # now: the previous decisions' observations; next: this step's (older transitions: this step's)
            sent = tr.get("msg_student", tr["student"]) if which == "now" else tr["student"]
            for j, (s, t) in enumerate(zip(tr[key_s], tr[key_t])):
                s_items.append((s[0], s[1].astype(np.int64), s[2]))
                t_items.append(t)
                team.append(k)
                m = sent[j] if sent is not None and j < len(sent) else None
                msgs.append(None if m is None else (m[0], m[1].astype(np.int64), m[2]))
        g = collate(s_items)
        feats = [[s[0] for s in tr[key_s]] for tr in teams]  # where each robot stands, read back if needed
        return g, collate_truth(t_items, g.slots.shape[1]), torch.tensor(team), (msgs, feats)

    def _policy(self, g: GraphBatch, team: torch.Tensor, detach: bool, msgs: tuple) -> torch.Tensor:
        """``msgs``: what ``_batch`` returns of the messages (their source observations, and each
        team's observation features, where positions are read back from)."""
        sources, feats = msgs
        h, mu = self.actor.encode(g)
        sent, keep = sent_vectors(self.actor, sources)
        keep, pos = where_heard(self.actor, feats, keep)
        rec, mask, rel = team_messages(sent.detach() if detach else sent, team, keep, pos)
        return self.actor.decide(g, h, mu, rec, mask, rel)

    def _critic_terms(self, teams: list[dict]):
        """Q(s, a) of both critics, the soft Bellman target y (no gradient through y), min over the
        critics of Q(s, every slot) (detached: what the actor follows), and the student batch."""
        g, gt, team, msgs = self._batch(teams, "now")
        g2, gt2, team2, msgs2 = self._batch(teams, "next")
        a = torch.tensor([x for tr in teams for x in tr["action"]])
        r = torch.tensor([x for tr in teams for x in tr["reward"]], dtype=torch.float32)
        d = torch.tensor([float(tr["done"]) for tr in teams for _ in tr["action"]])
        with torch.no_grad():
            alpha = self.log_alpha.exp()
            logp2 = self._policy(g2, team2, True, msgs2)
            qt = torch.min(self.q1_t(gt2), self.q2_t(gt2))
            v2 = (logp2.exp() * (qt - alpha * torch.nan_to_num(logp2, neginf=0.0))).sum(-1)
            y = r + self.cfg.gamma * (1 - d) * v2
        q1_all, q2_all = self.q1(gt), self.q2(gt)
        qmin = torch.min(q1_all, q2_all).detach()  # the actor's Q: one pass over the truth graphs serves both
        return q1_all.gather(1, a[:, None]).squeeze(1), q2_all.gather(1, a[:, None]).squeeze(1), y, qmin, (g, team, msgs)

    def update(self, teams: list[dict], actor: bool = True) -> dict:
        """One SAC update on a batch of team transitions; ``actor=False`` updates the critics (and
        their targets) only, as during ``critic_warmup`` (the actor's statistics are then absent)."""
        cfg = self.cfg
        q1, q2, y, qmin, (g, team, msgs) = self._critic_terms(teams)
        loss_q = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        self.opt_q.zero_grad()
        loss_q.backward()
        self.opt_q.step()
        if not actor:  # the actor's columns are left out (blank in metrics.csv), not NaN: a NaN is a real divergence
            self._update_targets()
            return {"loss_q": loss_q.item(), "alpha": self.log_alpha.detach().exp().item()}
        alpha = self.log_alpha.exp().detach()
        logp = self._policy(g, team, cfg.detach_messages, msgs)
        p = logp.exp()
        lp0 = torch.nan_to_num(logp, neginf=0.0)  # masked slots have p = 0
        loss_pi = (p * (alpha * lp0 - qmin)).sum(-1).mean()
        self.opt_actor.zero_grad()
        loss_pi.backward()
        self.opt_actor.step()
        entropy = -(p * lp0).sum(-1).detach()
        target = cfg.target_entropy_ratio * torch.log(g.slot_mask.sum(-1).float().clamp(min=2))
        loss_alpha = -(self.log_alpha * (target - entropy).mean())  # alpha grows when entropy is below target
        self.opt_alpha.zero_grad()
        loss_alpha.backward()
        self.opt_alpha.step()
        self._update_targets()
        return dict(zip(UPDATE_STATS, (loss_q.item(), loss_pi.item(), float(alpha), float(entropy.mean()))))

    @torch.no_grad()
    def _update_targets(self) -> None:
        for net, tgt in ((self.q1, self.q1_t), (self.q2, self.q2_t)):
            for p_, pt in zip(net.parameters(), tgt.parameters()):
                pt.mul_(1 - self.cfg.tau).add_(self.cfg.tau * p_)

    def critic_loss(self, teams: list[dict]) -> float:
        """Critic loss on a batch without updating (for tests and logging)."""
        with torch.no_grad():
            q1, q2, y, _, _ = self._critic_terms(teams)
            return float(F.mse_loss(q1, y) + F.mse_loss(q2, y))

    def state(self) -> dict:
        return {"policy": self.actor.state_dict(), "q1": self.q1.state_dict(), "q2": self.q2.state_dict(),
                "q1_t": self.q1_t.state_dict(), "q2_t": self.q2_t.state_dict(), "log_alpha": self.log_alpha.detach(),
                "opt_actor": self.opt_actor.state_dict(), "opt_q": self.opt_q.state_dict(),
                "opt_alpha": self.opt_alpha.state_dict(), "net_config": self.cfg.net}

    def load(self, blob: dict) -> None:
        for k in ("q1", "q2", "q1_t", "q2_t"):
            getattr(self, k).load_state_dict(blob[k])
        self.actor.load_state_dict(blob["policy"])
        with torch.no_grad():
            self.log_alpha.copy_(blob["log_alpha"])
        for k in ("opt_actor", "opt_q", "opt_alpha"):
            opt = getattr(self, k)
            opt.load_state_dict(blob[k])
            for group in opt.param_groups:  # the learning rates given now: loading brings back the saved ones
                group["lr"] = self.lrs[k]


def train_sac(cfg: SACConfig) -> None:
    """Rounds of: rollouts on Ray actors with the latest policy -> replay -> SAC updates."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = with_resolved_maps(cfg)
    ck = out / "ckpt.pt"
    blob = read_checkpoint(ck, "run checkpoint") if ck.exists() else None
    if blob is not None:  # resumed: the run's own network and weights; --init is not read again
        check_same_run(out, blob.get("config", {}), cfg, FIXED_ON_RESUME)
        cfg = replace(cfg, net=dict(blob.get("config", {}).get("net") or cfg.net))
    elif cfg.init:  # the actor is the policy it starts from: its architecture, not the defaults
        net = read_checkpoint(cfg.init).get("net_config")
        if net:
            cfg = replace(cfg, net=dict(net))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    learner = SACLearner(replace(cfg, init=None) if blob is not None else cfg)
    done_updates, replay = 0, []
    if blob is not None:
        learner.load(blob)
        done_updates = blob["updates"]
        print(f"resumed after {done_updates} updates")
    shards = ReplayShards(out / "replay", cfg.replay)
    replay = shards.load()
    bar = tqdm(total=cfg.updates, initial=done_updates, desc="SAC updates", unit="upd")
    round_ = done_updates // max(cfg.updates_per_round, 1)
    pool = RolloutPool(SACWorker, asdict(cfg), cfg.workers, cfg.ray_address)
    while done_updates < cfg.updates:
        t0 = time.time()
        state = {k: v.clone() for k, v in learner.actor.state_dict().items()}
        jobs = [(int(rng.integers(0, 1 << 30)), 500_000 + 1000 * round_ + k) for k in range(cfg.episodes_per_round)]
        pool.set_weights(state)
        res = pool.map(jobs)
        env_steps = sum(e["steps"] for _, e in res) * cfg.robots
        new_trans = [t for trans, _ in res for t in trans]
        replay = (replay + new_trans)[-cfg.replay:]
        t_roll = time.time() - t0
        stats = []
        t1 = time.time()
        if len(replay) >= cfg.start_after:
            for _ in range(cfg.updates_per_round):
                idx = rng.choice(len(replay), cfg.batch_teams, replace=False)
                stats.append(learner.update([replay[i] for i in idx], actor=done_updates >= cfg.critic_warmup))
                done_updates += 1
                bar.update()
        t_upd = time.time() - t1
        row = {"round": round_, "updates": done_updates, "replay": len(replay),
               "env_steps_per_s": env_steps / max(t_roll, 1e-9), "updates_per_s": len(stats) / max(t_upd, 1e-9),
               "rollout_success": float(np.mean([e["success"] for _, e in res])),
               "rollout_D": float(np.mean([e["D"] for _, e in res])),
               "rollout_return": float(np.mean([e["return"] for _, e in res]))}
        # every row has every column (blank before updates start): a new file's header is the first row's keys
        row |= {k: float(np.mean(v)) if (v := [s[k] for s in stats if k in s]) else "" for k in UPDATE_STATS}
        append_metrics_row(out / "metrics.csv", row)
        tqdm.write(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}))
        shards.append(new_trans)  # only this round's transitions are written (the buffer is never rewritten)
        blob = learner.state() | {"updates": done_updates, "config": asdict(cfg)}
        save_whole(blob, ck)
        save_policy(out / "policy.pt", learner.actor.state_dict(), cfg.net, {"method": "SAC fine-tune", "updates": done_updates})
        round_ += 1
    bar.close()
    pool.close()  # the rollout actors, and Ray when the pool started it
