"""The learned planner: the attention policy; its message is the 64-float current-state vector.

`learned` shares only that message (256 bytes); `learned-global` also shares the belief map (the
paper's global_map variant: the observation is built on the union of shared maps). Deployment is
greedy (argmax); training samples.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from agent.networks import MESSAGE_DIM, GraphBatch, PolicyNet, collate, obs_item
from agent.planners import DEFAULT_CHECKPOINT, MESSAGE_ABLATIONS, MESSAGE_FORMATS, CheckpointError
from comms.schema import VECTOR_KINDS, Payload



def load_policy(path: str | Path | None = None) -> PolicyNet:
    from agent.networks import NetConfig

    path = Path(path or DEFAULT_CHECKPOINT)
    if not path.exists():
        raise CheckpointError(f"{path}: no policy checkpoint (train one with `bwexplore train` or pass --checkpoint)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
        net = PolicyNet(NetConfig(**blob["net_config"]))
        net.load_state_dict(blob["policy"])
    except Exception as exc:  # torch raises many types for foreign files
        raise CheckpointError(f"{path}: not a bwexplore policy checkpoint ({exc})") from None
    net.eval()
    return net


_CACHE: dict[str, PolicyNet] = {}


def shared_policy(path: str | Path | None = None) -> PolicyNet:
    """One loaded network per process, shared by every robot planner in it (weights are read-only)."""
    key = str(path or DEFAULT_CHECKPOINT)
    if key not in _CACHE:
        # one decision is a small graph: extra intra-op threads only fight the other robots' processes
        torch.set_num_threads(1)
        _CACHE[key] = load_policy(path)
    return _CACHE[key]


class LearnedPlanner:
    name = "learned"
    shares_map = False

    def __init__(self, net: PolicyNet | None = None, checkpoint: str | Path | None = None, sample: bool = False,
                 share_map: bool = False, message_ablation: str | None = None, message_format: str = "f32"):
        if message_ablation not in (None, *MESSAGE_ABLATIONS):
            raise ValueError(f"message ablation must be one of {MESSAGE_ABLATIONS}, got {message_ablation!r}")
        self.net = net if net is not None else shared_policy(checkpoint)
        self.sample = sample
        self.message_ablation = message_ablation
        if message_format not in MESSAGE_FORMATS:  # (checked by name in agent.planners.check_options)
            raise ValueError(f"message format must be one of {', '.join(MESSAGE_FORMATS)}, got {message_format!r}")
        self.message_format = message_format  # how the vector travels: f32, or quantised f16 / q8 / q4
        self.shares_map = share_map
        if share_map:
            self.name = "learned-global"

    def reset(self, robot: int, n_robots: int, seed: int) -> None:
        self.robot = robot
        self.rng = np.random.default_rng(seed)
        self._cache = None
        self._last_mu: np.ndarray | None = None  # the state vector of the last decision: the next message
        self.ablation_rng = np.random.default_rng(seed + 1)  # its own stream: sampling stays as without ablation
        self.encoder_passes = 0  # one per step: compose encodes, decide reuses it (tested)

    @classmethod
    @torch.inference_mode()
    def prepare_team(cls, planners: list["LearnedPlanner"], observations: list) -> None:
        """In-process teams: one padded encoder pass for every robot's observation of this step
        (instead of one pass per robot); each planner's compose and decide then use its slice."""
        by_net: dict[int, list[int]] = {}
        for k, p in enumerate(planners):
            by_net.setdefault(id(p.net), []).append(k)
        for ks in by_net.values():
            if len(ks) < 2:
                continue
            net = planners[ks[0]].net
            g = collate([obs_item(observations[k]) for k in ks])
            h, mu = net.encode(g)
            for j, k in enumerate(ks):
                n = len(observations[k].features)
                gk = GraphBatch(g.feats[j:j + 1, :n], g.node_mask[j:j + 1, :n], g.adj[j:j + 1, :n, :n],
                                g.current[j:j + 1], g.slots[j:j + 1], g.slot_mask[j:j + 1])
                p = planners[k]
                p._cache = (observations[k], gk, h[j:j + 1, :n], mu[j:j + 1])
                p.encoder_passes += 1

    @torch.inference_mode()
    def _encode(self, obs):
        g = collate([obs_item(obs)])
        h, mu = self.net.encode(g)
        self._cache = (obs, g, h, mu)
        self.encoder_passes += 1
        return mu

    def compose(self, view) -> Payload:
        """The message is the 64-float state vector of the robot's last decision (the current node's
        state on the observation it decided on, one step ago; the header carries its position now).
        So the step's one observation is built after receiving, with team mates' fresh positions,
        and one encoder pass serves both that decision and the next message. Before the first
        decision there is no state: the message is the position (and the map, for learned-global)."""
        if self._last_mu is None:
            return Payload.map(view.belief) if self.shares_map else Payload()
        if self.shares_map:
            return Payload.map_and_vector(view.belief, self._last_mu)
        return Payload.vector(self._last_mu, self.message_format)

    @torch.inference_mode()
    def note_observation(self, obs) -> None:
        """The step's waypoint was chosen for this robot: keep the state vector for the next message."""
        if self._cache is None or self._cache[0] is not obs:
            self._encode(obs)
        self._last_mu = self._cache[3][0].numpy().copy()

    @torch.inference_mode()
    def decide(self, obs, inbox, view) -> int:
        if self._cache is None or self._cache[0] is not obs:
            self._encode(obs)  # decide without compose (e.g. a caller that drives decide alone)
        _, g, h, mu = self._cache
        self._last_mu = mu[0].numpy().copy()
        vecs = np.array([m.vector() for m in inbox if m.kind in VECTOR_KINDS and m.sender != self.robot],
                        np.float32).reshape(-1, MESSAGE_DIM)
        vecs = self._ablate(vecs)
        rec = torch.from_numpy(vecs.reshape(1, len(vecs), MESSAGE_DIM))
        logp = self.net.decide(g, h, mu, rec, torch.ones(1, len(vecs), dtype=torch.bool))[0].numpy()
        if self.sample:
            p = np.exp(logp - logp.max())
            p /= p.sum()
            slot = int(self.rng.choice(len(p), p=p))
        else:
            slot = int(np.argmax(logp))
        row = obs.neighbours[obs.current]
        return int(obs.node_ids[row[slot]])

    def _ablate(self, vecs: np.ndarray) -> np.ndarray:
        """The message ablation (a test of communication learning; positions are kept, they come
        with the header): 'zero' hears every vector as zeros, 'shuffle' hears each sender's vector
        as another sender's (a seeded derangement)."""
        if self.message_ablation == "zero":
            return np.zeros_like(vecs)
        if self.message_ablation == "shuffle" and len(vecs) > 1:
            shift = 1 + int(self.ablation_rng.integers(len(vecs) - 1))  # a cyclic shift moves every vector
            return np.roll(vecs, shift, axis=0)
        return vecs
