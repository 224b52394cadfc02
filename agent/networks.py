"""The attention policy with learned 256-byte messages, and the privileged Q-network (DESIGN.md s.3).

Policy, per robot graph (nodes padded to the batch's largest graph, never to a fixed 360):
  embed 5 -> d; encoder: L masked self-attention layers (pre-LN, residual, FF), a node attends only
  to its graph neighbours; current-state decoder: cross-attention from the current node to all
  nodes, concatenated with the current node's feature and projected to d: this vector mu IS the
  message; cooperation decoder: cross-attention from mu to the received messages (any number,
  plus a learned "null" key so zero messages is well defined: F_co is then a function of mu alone);
  pointer: single-head attention of F_co over the current node's neighbour slots, tanh-clipped at
  10, padded / non-neighbour slots masked to -inf.
Q-network: the same encoder over the ground-truth graph, no communication; Q per neighbour slot.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from agent.graph import K_ACTIONS, N_FEATURES, Observation, team_positions
from comms.schema import LEARNED_DIM as MESSAGE_DIM  # one constant: the wire format fixes it


@dataclass
class NetConfig:
    d: int = 64
    heads: int = 8
    layers: int = 6
    ff: int = 512
    clip: float = 10.0
    intent_head: bool = False  # training aid: predict the sender's target direction from its message
    coverage_head: bool = False  # training aid: from the team context, at which own-utility nodes utility remains for the team
    message_positions: bool = False  # a received message's key also holds where its sender is, relative to the receiver
    slot_reader: bool = False  # each action slot reads the messages placed where their senders stand from it (needs message_positions)

    def to_dict(self) -> dict:
        return asdict(self)


class Attention(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.h = heads
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d, 2 * d)
        self.o = nn.Linear(d, d)

    def forward(self, x: torch.Tensor, mem: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """x (B, Nq, d) attends to mem (B, Nk, d); mask (B, Nq, Nk) bool, True = allowed."""
        b, nq, d = x.shape
        nk = mem.shape[1]
        q = self.q(x).view(b, nq, self.h, d // self.h).transpose(1, 2)
        k, v = self.kv(mem).view(b, nk, 2, self.h, d // self.h).permute(2, 0, 3, 1, 4)
        m = None if mask is None else mask[:, None]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=m)
        return self.o(out.transpose(1, 2).reshape(b, nq, d))


class Block(nn.Module):
    """Pre-LayerNorm attention + feed-forward block with residuals."""

    def __init__(self, c: NetConfig):
        super().__init__()
        self.ln_q = nn.LayerNorm(c.d)
        self.ln_kv = nn.LayerNorm(c.d)
        self.att = Attention(c.d, c.heads)
        self.ln_ff = nn.LayerNorm(c.d)
        self.ff = nn.Sequential(nn.Linear(c.d, c.ff), nn.ReLU(), nn.Linear(c.ff, c.d))

    def forward(self, x: torch.Tensor, mem: torch.Tensor | None = None, mask: torch.Tensor | None = None) -> torch.Tensor:
        kv = self.ln_kv(x if mem is None else mem)
        x = x + self.att(self.ln_q(x), kv, mask)
        return x + self.ff(self.ln_ff(x))


class GraphEncoder(nn.Module):
    def __init__(self, c: NetConfig, n_features: int = N_FEATURES):
        super().__init__()
        self.embed = nn.Linear(n_features, c.d)
        self.blocks = nn.ModuleList(Block(c) for _ in range(c.layers))
        self.ln = nn.LayerNorm(c.d)

    def forward(self, feats: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        x = self.embed(feats)
        for blk in self.blocks:
            x = blk(x, mask=adj)
        return self.ln(x)


@dataclass
class GraphBatch:
    """Padded tensors of a list of observations."""

    feats: torch.Tensor  # (B, N, 5)
    node_mask: torch.Tensor  # (B, N) bool
    adj: torch.Tensor  # (B, N, N) bool: j in neighbours(i), self included; padding attends to itself
    current: torch.Tensor  # (B,) long
    slots: torch.Tensor  # (B, K) long: node index of each action slot (0 where invalid)
    slot_mask: torch.Tensor  # (B, K) bool

    def to(self, device: torch.device | str) -> "GraphBatch":
        """The batch on a training device (the learner on a GPU; rollouts stay on the CPU)."""
        return GraphBatch(*(getattr(self, f).to(device) for f in ("feats", "node_mask", "adj", "current", "slots",
                                                                   "slot_mask")))



def collate(items: list[tuple[np.ndarray, np.ndarray, int]]) -> GraphBatch:
    """items: (features (n, 5), neighbours (n, K) with -1 padding, current index)."""
    b = len(items)
    n = max(len(f) for f, _, _ in items)
    feats = np.zeros((b, n, N_FEATURES), np.float32)
    node_mask = np.zeros((b, n), bool)
    adj = np.zeros((b, n, n), bool)
    cur = np.zeros(b, np.int64)
    slots = np.zeros((b, K_ACTIONS), np.int64)
    smask = np.zeros((b, K_ACTIONS), bool)
    idx = np.arange(n)
    for g, (f, nb, c) in enumerate(items):
        m = len(f)
        feats[g, :m] = f
        node_mask[g, :m] = True
        rows, cols = np.nonzero(nb >= 0)
        adj[g, rows, nb[rows, cols]] = True
        adj[g, idx, idx] = True
        cur[g] = c
        row = nb[c]
        ok = row >= 0
        smask[g, : ok.sum()] = True
        slots[g, : ok.sum()] = row[ok]
    return GraphBatch(torch.from_numpy(feats), torch.from_numpy(node_mask), torch.from_numpy(adj),
                      torch.from_numpy(cur), torch.from_numpy(slots), torch.from_numpy(smask))


def obs_item(obs: Observation) -> tuple[np.ndarray, np.ndarray, int]:
    return obs.features, obs.neighbours, obs.current


def _gather_nodes(h: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """h (B, N, d), idx (B, K) -> (B, K, d)."""
    return torch.gather(h, 1, idx[..., None].expand(-1, -1, h.shape[-1]))


class SlotReader(nn.Module):
    """Per action slot, a read of the received messages, added to the slot's logit.

    Why: the pointer scores every slot against one team context, a single d-vector that one
    attention read condensed from all messages; which of the robot's moves a team mate's message
    concerns (this way lies the room it has covered, that way the one it heads to) has to survive
    that condensation. Here each slot's node state attends to the messages, each keyed also by
    where its sender stands from that slot (the slot's offset is its node's first two features,
    the sender's the header's, both / POS_SCALE_M), plus a null key (no message heard is well
    defined). The output layer starts at zero, so a policy fine-tuned from one without the reader
    starts out deciding exactly as that one."""

    def __init__(self, c: NetConfig):
        super().__init__()
        self.pos = nn.Sequential(nn.Linear(2, c.d), nn.ReLU(), nn.Linear(c.d, c.d))
        self.ln_q = nn.LayerNorm(c.d)
        self.ln_k = nn.LayerNorm(c.d)
        self.att = Attention(c.d, c.heads)
        self.null = nn.Parameter(torch.zeros(1, 1, 1, c.d))
        self.out = nn.Sequential(nn.Linear(2 * c.d, c.d), nn.ReLU(), nn.Linear(c.d, 1))
        nn.init.zeros_(self.out[2].weight)
        nn.init.zeros_(self.out[2].bias)

    def forward(self, hs: torch.Tensor, slot_rel: torch.Tensor, msgs: torch.Tensor, received_rel: torch.Tensor,
                received_mask: torch.Tensor) -> torch.Tensor:
        """hs (B, K, d) slot node states, slot_rel (B, K, 2), msgs (B, M, d) the messages through
        coop_in, received_rel (B, M, 2), received_mask (B, M) -> (B, K) logit bonus."""
        b, k, d = hs.shape
        m = msgs.shape[1]
        keys = msgs[:, None] + self.pos(received_rel[:, None] - slot_rel[:, :, None])  # (B, K, M, d)
        keys = torch.cat([self.null.expand(b, k, 1, d), keys], 2).reshape(b * k, m + 1, d)
        mask = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=hs.device), received_mask], 1)
        mask = mask[:, None, None, :].expand(b, k, 1, m + 1).reshape(b * k, 1, m + 1)
        r = self.att(self.ln_q(hs).reshape(b * k, 1, d), self.ln_k(keys), mask).reshape(b, k, d)
        return self.out(torch.cat([r, hs], -1)).squeeze(-1)


class _GraphStateNet(nn.Module):
    """Shared trunk of actor and critic: graph encoder, then the current-state decoder (the current
    node cross-attending to all nodes)."""

    def __init__(self, c: NetConfig | None):
        super().__init__()
        c = c or NetConfig()
        self.config = c
        self.encoder = GraphEncoder(c)
        self.state_dec = Block(c)

    def graph_state(self, g: GraphBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(node features (B, N, d), current node feature (B, 1, d), decoded state (B, 1, d))."""
        h = self.encoder(g.feats, g.adj)
        cur = _gather_nodes(h, g.current[:, None])
        return h, cur, self.state_dec(cur, h, g.node_mask[:, None, :])


class PolicyNet(_GraphStateNet):
    def __init__(self, c: NetConfig | None = None):
        super().__init__(c)
        c = self.config
        self.msg_proj = nn.Linear(2 * c.d, MESSAGE_DIM)
        self.coop_in = nn.Linear(MESSAGE_DIM, c.d)
        self.coop_dec = Block(c)
        self.null_msg = nn.Parameter(torch.zeros(1, 1, c.d))
        self.ptr_q = nn.Linear(c.d, c.d)
        self.ptr_k = nn.Linear(c.d, c.d)
        # auxiliary (training only): the message must say where its sender is heading -- what the
        # sender knows (its own map, its expert target) that a receiver does not
        self.intent = nn.Linear(MESSAGE_DIM, 2) if c.intent_head else None
        # auxiliary (training only): from the team context (what the receiver decoded of the
        # messages) and a node's own features, does utility the receiver still sees there remain
        # for the team? Team mates' coverage is what a robot without map sharing lacks most.
        self.coverage = (nn.Sequential(nn.Linear(2 * c.d, c.d), nn.ReLU(), nn.Linear(c.d, 1))
                         if c.coverage_head else None)
        # where a message comes from: a sender's vector is computed in its own frame (its graph is
        # relative to itself), so without its position a receiver cannot place what it says (which
        # part of the map that sender has covered, where it heads). The sender's offset (its header's
        # position, where it stands now, one move on from where it computed the vector, minus the
        # receiver's, / POS_SCALE_M) is embedded and added to the message's key and value; the last
        # layer starts at zero, so a policy fine-tuned from one without it starts out deciding
        # exactly as that one.
        self.msg_pos = (nn.Sequential(nn.Linear(2, c.d), nn.ReLU(), nn.Linear(c.d, c.d))
                        if c.message_positions else None)
        if self.msg_pos is not None:
            nn.init.zeros_(self.msg_pos[2].weight)
            nn.init.zeros_(self.msg_pos[2].bias)
        if c.slot_reader and not c.message_positions:
            raise ValueError("slot_reader places messages where their senders stand: it needs message_positions")
        self.reader = SlotReader(c) if c.slot_reader else None

    def encode(self, g: GraphBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (node features (B, N, d), message mu (B, 64))."""
        h, cur, dec = self.graph_state(g)
        mu = self.msg_proj(torch.cat([dec, cur], -1)).squeeze(1)
        return h, mu

    def team_context(self, mu: torch.Tensor, coop: torch.Tensor, received_mask: torch.Tensor,
                     received_rel: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 1, d): the robot's state attending over the received messages (and a null one);
        ``coop`` (B, M, d): the messages through ``coop_in`` (computed once in ``decide``, where the
        slot reader reads them too); ``received_rel`` (B, M, 2): each sender's offset from the
        receiver (read with ``message_positions``)."""
        b = mu.shape[0]
        q = self.coop_in(mu)[:, None]
        msgs = coop
        if self.msg_pos is not None:
            if received_rel is None:
                raise ValueError("this policy reads where messages come from: pass received_rel")
            msgs = msgs + self.msg_pos(received_rel)
        keys = torch.cat([self.null_msg.expand(b, -1, -1), msgs], 1)
        mask = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=mu.device), received_mask], 1)[:, None, :]
        return self.coop_dec(q, keys, mask)

    def coverage_logits(self, h: torch.Tensor, f_co: torch.Tensor) -> torch.Tensor:
        """(B, N) logits that a node's utility remains for the team (the coverage head)."""
        return self.coverage(torch.cat([h, f_co.expand(-1, h.shape[1], -1)], -1)).squeeze(-1)

    def decide(self, g: GraphBatch, h: torch.Tensor, mu: torch.Tensor, received: torch.Tensor,
               received_mask: torch.Tensor, received_rel: torch.Tensor | None = None, return_context: bool = False):
        """Log-probabilities over the K action slots (and the team context, if asked).

        received (B, M, 64) messages from other robots, received_mask (B, M) bool (M may be 0),
        received_rel (B, M, 2) their senders' offsets (``team_messages``).
        """
        coop = self.coop_in(received)  # (B, M, d)
        f_co = self.team_context(mu, coop, received_mask, received_rel)  # (B, 1, d)
        hs = _gather_nodes(h, g.slots)  # (B, K, d)
        k = self.ptr_k(hs)
        logits = (self.ptr_q(f_co) * k).sum(-1) / math.sqrt(k.shape[-1])
        if self.reader is not None:
            slot_rel = _gather_nodes(g.feats[..., :2], g.slots)  # each slot's offset from the robot
            logits = logits + self.reader(hs, slot_rel, coop, received_rel, received_mask)
        logits = self.config.clip * torch.tanh(logits)
        logits = logits.masked_fill(~g.slot_mask, float("-inf"))
        logp = F.log_softmax(logits, -1)
        return (logp, f_co) if return_context else logp


class QNet(_GraphStateNet):
    """Privileged critic: Q(s, slot) from the ground-truth graph; no communication layer."""

    def __init__(self, c: NetConfig | None = None):
        super().__init__(c)
        c = self.config
        self.head = nn.Sequential(nn.Linear(2 * c.d, c.d), nn.ReLU(), nn.Linear(c.d, 1))

    def forward(self, g: GraphBatch) -> torch.Tensor:
        h, _, state = self.graph_state(g)
        k = _gather_nodes(h, g.slots)
        q = self.head(torch.cat([state.expand(-1, k.shape[1], -1), k], -1)).squeeze(-1)
        return q.masked_fill(~g.slot_mask, 0.0)


QUANT_LEVELS = {"q8": 127, "q4": 7}  # comms.schema's int8 and 4-bit codes: v ~ scale * round(v / scale)


def fake_quantise(mu: torch.Tensor, fmt: str) -> torch.Tensor:
    """What a receiver decodes of vectors sent in format ``fmt`` (comms.schema.quantise then
    dequantise: float16, or a per-message float16 scale max|v| / levels and rounded codes), with a
    straight-through gradient: the forward pass sees the quantisation error, the backward pass
    treats it as the identity, so quantisation-aware training still trains the senders."""
    if fmt == "f32":
        return mu
    if fmt == "f16":
        q = mu.half().float()
    else:
        levels = QUANT_LEVELS[fmt]
        scale = (mu.detach().abs().amax(-1, keepdim=True) / levels).clamp_min(6.2e-5).half().float()
        q = torch.clamp(torch.round(mu / scale), -levels, levels) * scale
    return mu + (q - mu).detach()


def sent_vectors(net: "PolicyNet", sources: list[tuple | None], device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """For training: each robot's message recomputed from the observation deployment computed it
    from (its previous decision; None: it sent no vector yet). Returns the vectors (B, 64) and the
    (B, B) receiver x sender mask of who sent one (for ``team_messages``' ``keep``)."""
    b = len(sources)
    has = torch.tensor([m is not None for m in sources], device=device)
    sent = torch.zeros(b, MESSAGE_DIM, device=device)
    if has.any():
        sent[has] = net.encode(collate([m for m in sources if m is not None]).to(device))[1]
    return sent, has[None, :].expand(b, b).clone()


def where_heard(net: "PolicyNet", teams: list[list[np.ndarray]], keep: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """For training batches of team steps (each a list of its robots' observation features), what
    ``team_messages`` needs of where messages come from: for a policy that reads message positions,
    every robot's position (B, 2), read back from the features (``agent.graph.team_positions``),
    and ``keep`` with the rows of robots whose team's positions do not read back cleared (they hear
    nothing rather than a wrong offset); for any other policy ``keep`` as it is and None (nothing
    read back: no work)."""
    if net.msg_pos is None:
        return keep, None
    pos, placed = [], []
    for feats in teams:
        p = team_positions(feats)
        placed += [p is not None] * len(feats)
        pos.append(p if p is not None else np.zeros((len(feats), 2), np.float32))
    placed_t = torch.tensor(placed, dtype=torch.bool, device=keep.device)
    return keep & placed_t[:, None], torch.from_numpy(np.concatenate(pos)).to(keep.device)


def team_messages(mu: torch.Tensor, team: torch.Tensor, keep: torch.Tensor | None = None,
                  pos: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For a batch of robots grouped into teams (``team`` (B,) long, equal id = same team step),
    the messages each robot receives from its team mates: (B, M, 64), mask (B, M), M = max team
    size - 1, and each sender's offset from the receiver (B, M, 2) from robot positions ``pos``
    (B, 2) (zeros without). ``keep`` (B, B) bool optionally drops links (simulated loss during
    training)."""
    b = mu.shape[0]
    same = (team[:, None] == team[None, :]) & ~torch.eye(b, dtype=torch.bool, device=mu.device)
    if keep is not None:
        same &= keep
    m = int(same.sum(1).max().item()) if b else 0
    order = torch.argsort((~same).to(torch.int8), dim=1, stable=True)[:, :m]  # senders first
    mask = torch.gather(same, 1, order)
    rel = (pos[order] - pos[:, None]) if pos is not None else mu.new_zeros(b, m, 2)
    return mu[order], mask, rel
