"""The policy's forward pass in NumPy, for deployment: no torch in a planning process.

Why: importing torch costs about 2.4 s and 150 MB per process, more than a whole short episode, and
the network (agent/networks.py ``PolicyNet``) is small enough that its inference is a handful of
matrix products. Training keeps torch; every decision at deployment runs here, on the same weights
(tested against ``PolicyNet``: same actions, log-probabilities equal to float32 rounding).

Two things make it faster than the padded torch batch, not just lighter:
- a team's graphs are *packed*, not padded: the linear layers and feed-forwards run once on all
  robots' nodes stacked (sum of graph sizes, not robots x the largest graph);
- graph attention is sparse (a compiled kernel over each node's neighbour list, about 26 keys),
  not a dense n x n score matrix masked to the neighbours.

Weights come from a ``.npz`` sidecar of the checkpoint (``export_npz``), which records the SHA-256
of the ``.pt`` it was made from; a sidecar that does not match its checkpoint is never used.
Without one, the checkpoint is read with torch once and the sidecar is written to a user cache.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numba as nb
import numpy as np

EPS = 1e-5  # torch.nn.LayerNorm's default


def limit_blas_threads() -> None:
    """One BLAS thread in this whole process, from now on: a process-wide setting, so it is made
    by process entry points (the ``bwexplore`` commands that simulate or plan, the episode workers
    of bench and sweep, the training rollout workers), never as a side effect of loading a policy.

    Why one: the policy's products are tiny (hundreds of rows by 64), and OpenBLAS's worker threads
    only spin against the other robots and the world on a small machine (measured on the 2-core
    machine: a (300, 64) x (64, 512) product takes 0.18 ms on one thread, 4-16 ms with two while
    other processes run). A process may hold several OpenBLAS copies (NumPy's, OpenCV's, SciPy's):
    the ones loaded so far are limited now, the environment variable makes any loaded later (and
    in processes started from this one) start with one thread; forked processes inherit both."""
    from threadpoolctl import threadpool_limits

    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    threadpool_limits(1, user_api="blas")


def file_sha256(path: Path) -> str:
    """A file's content hash (hex): what identifies a checkpoint, wherever it was copied."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def sidecar_path(checkpoint: Path) -> Path:
    return checkpoint.with_suffix(".npz")


def _cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "bwexplore" / "policies"


def export_npz(checkpoint: Path, out: Path | None = None) -> Path:
    """Write the NumPy weights of a torch policy checkpoint (needs torch), tagged with its hash."""
    from agent.checkpoint import read_checkpoint

    checkpoint = Path(checkpoint)
    blob = read_checkpoint(checkpoint)
    arrays = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in blob["policy"].items()}
    meta = {"net_config": blob["net_config"], "source_sha256": file_sha256(checkpoint)}
    out = Path(out) if out is not None else sidecar_path(checkpoint)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=out.stem + ".", suffix=".tmp.npz")  # per writer:
    try:  # processes exporting the same checkpoint at once each replace the file whole
        with os.fdopen(fd, "wb") as f:
            np.savez(f, __meta__=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
        os.replace(tmp, out)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
    return out


def _read_npz(path: Path, sha: str) -> tuple[dict, dict] | None:
    try:
        with np.load(path) as z:
            meta = json.loads(bytes(z["__meta__"]).decode())
            if meta.get("source_sha256") != sha:
                return None
            return {k: z[k] for k in z.files if k != "__meta__"}, meta["net_config"]
    except Exception:  # noqa: BLE001 -- a damaged file of any kind (zipfile.BadZipFile, truncation): rebuild it
        return None


def load_weights(checkpoint: Path) -> tuple[dict, dict]:
    """(state dict as float32 arrays, net config) of a checkpoint, from a matching sidecar if any."""
    checkpoint = Path(checkpoint)
    sha = file_sha256(checkpoint)
    for cand in (sidecar_path(checkpoint), _cache_dir() / f"{sha}.npz"):
        if cand.exists() and (got := _read_npz(cand, sha)) is not None:
            return got
    path = export_npz(checkpoint, _cache_dir() / f"{sha}.npz")
    got = _read_npz(path, sha)
    assert got is not None
    return got


@nb.njit(cache=True, nogil=True)
def _key_lists(nbr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per packed node, the nodes it attends to: itself first, then its neighbours (global packed
    indices; -1 entries and a repeat of itself dropped, as the dense mask counts each once)."""
    n, kk = nbr.shape
    idx = np.empty((n, kk + 1), np.int64)
    cnt = np.empty(n, np.int64)
    for i in range(n):
        m = 1
        idx[i, 0] = i
        for j in range(kk):
            t = nbr[i, j]
            if t >= 0 and t != i:
                idx[i, m] = t
                m += 1
        cnt[i] = m
    return idx, cnt


@nb.njit(cache=True, nogil=True, fastmath=True)
def _neighbour_attention(q, kv, idx, cnt, heads, out):
    """Graph self-attention on packed nodes: node i attends to ``idx[i, :cnt[i]]``, per head
    softmax(q.k / sqrt(dh)) over those keys, weighted sum of their values. kv = [k | v] (n, 2d).
    Sparse: about 26 keys per node instead of every node of its graph masked down to those."""
    n, d = q.shape
    dh = d // heads
    scale = np.float32(1.0 / np.sqrt(dh))
    s = np.empty(idx.shape[1], np.float32)
    acc = np.empty(dh, np.float32)
    for i in range(n):
        m = cnt[i]
        for hh in range(heads):
            o = hh * dh
            mx = np.float32(-np.inf)
            for a in range(m):
                r = idx[i, a]
                dot = np.float32(0.0)
                for c in range(dh):
                    dot += q[i, o + c] * kv[r, o + c]
                dot *= scale
                s[a] = dot
                if dot > mx:
                    mx = dot
            tot = np.float32(0.0)
            for a in range(m):
                s[a] = np.exp(s[a] - mx)
                tot += s[a]
            acc[:] = 0.0
            for a in range(m):
                r = idx[i, a]
                w = s[a]
                for c in range(dh):
                    acc[c] += w * kv[r, d + o + c]
            for c in range(dh):
                out[i, o + c] = acc[c] / tot


@nb.njit(cache=True, nogil=True, fastmath=True)
def _layer_norm(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """torch.nn.LayerNorm over the last axis of a (n, d) array (biased variance, eps 1e-5)."""
    n, d = x.shape
    out = np.empty_like(x)
    for i in range(n):
        mu = np.float32(0.0)
        for c in range(d):
            mu += x[i, c]
        mu /= d
        var = np.float32(0.0)
        for c in range(d):
            t = x[i, c] - mu
            var += t * t
        inv = np.float32(1.0) / np.sqrt(var / d + np.float32(EPS))
        for c in range(d):
            out[i, c] = (x[i, c] - mu) * inv * w[c] + b[c]
    return out


def _softmax_rows(s: np.ndarray) -> np.ndarray:
    s = s - s.max(-1, keepdims=True)
    np.exp(s, out=s)
    s /= s.sum(-1, keepdims=True)
    return s


@dataclass(frozen=True)
class _Linear:
    w: np.ndarray  # (in, out), contiguous
    b: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y = x @ self.w
        y += self.b
        return y


class _Block:
    """networks.Block: pre-LN attention (queries x, keys/values mem) + feed-forward, residuals."""

    def __init__(self, sd: dict, p: str, heads: int):
        lin = lambda name: _Linear(np.ascontiguousarray(sd[f"{p}{name}.weight"].T), sd[f"{p}{name}.bias"])
        self.ln_q = (sd[f"{p}ln_q.weight"], sd[f"{p}ln_q.bias"])
        self.ln_kv = (sd[f"{p}ln_kv.weight"], sd[f"{p}ln_kv.bias"])
        self.ln_ff = (sd[f"{p}ln_ff.weight"], sd[f"{p}ln_ff.bias"])
        self.q, self.kv, self.o = lin("att.q"), lin("att.kv"), lin("att.o")
        self.ff1, self.ff2 = lin("ff.0"), lin("ff.2")
        self.h = heads

    def feed_forward(self, x: np.ndarray) -> np.ndarray:
        y = self.ff1(_layer_norm(x, *self.ln_ff))
        np.maximum(y, 0, out=y)
        return x + self.ff2(y)

    def attend(self, q: np.ndarray, k: np.ndarray, v: np.ndarray, bias: np.ndarray | None) -> np.ndarray:
        """q (nq, d), k, v (nk, d); bias (nq, nk) additive (0 or -inf) -> (nq, d)."""
        nq, d = q.shape
        dh = d // self.h
        qh = q.reshape(nq, self.h, dh).transpose(1, 0, 2)
        kh = k.reshape(-1, self.h, dh).transpose(1, 2, 0)
        vh = v.reshape(-1, self.h, dh).transpose(1, 0, 2)
        s = qh @ kh
        s *= 1.0 / np.sqrt(dh)
        if bias is not None:
            s += bias
        return (_softmax_rows(s) @ vh).transpose(1, 0, 2).reshape(nq, d)


class _SlotReader:
    """networks.SlotReader: each slot's node state attends to the messages keyed by where their
    senders stand from the slot (and a null key); a small MLP turns the read into a logit bonus."""

    def __init__(self, sd: dict, heads: int):
        lin = lambda name: _Linear(np.ascontiguousarray(sd[f"reader.{name}.weight"].T), sd[f"reader.{name}.bias"])
        self.pos0, self.pos2 = lin("pos.0"), lin("pos.2")
        self.ln_q = (sd["reader.ln_q.weight"], sd["reader.ln_q.bias"])
        self.ln_k = (sd["reader.ln_k.weight"], sd["reader.ln_k.bias"])
        self.q, self.kv, self.o = lin("att.q"), lin("att.kv"), lin("att.o")
        self.null = sd["reader.null"].reshape(1, -1)
        self.out0, self.out2 = lin("out.0"), lin("out.2")
        self.h = heads

    def __call__(self, hs: np.ndarray, slot_rel: np.ndarray, msgs: np.ndarray, received_rel: np.ndarray) -> np.ndarray:
        """hs (K, d), slot_rel (K, 2), msgs (M, d) through coop_in, received_rel (M, 2) -> (K,)."""
        k, d = hs.shape
        m = len(msgs)
        hid = self.pos0((received_rel[None] - slot_rel[:, None]).reshape(-1, 2))  # (K*M, d)
        np.maximum(hid, 0, out=hid)
        keys = np.concatenate([np.broadcast_to(self.null, (k, 1, d)),
                               (msgs[None] + self.pos2(hid).reshape(k, m, d))], 1)  # (K, M+1, d)
        kv = self.kv(_layer_norm(keys.reshape(-1, d), *self.ln_k)).reshape(k, m + 1, 2 * d)
        q = self.q(_layer_norm(hs, *self.ln_q))  # (K, d)
        dh = d // self.h
        qh = q.reshape(k, self.h, 1, dh)
        kh = kv[..., :d].reshape(k, m + 1, self.h, dh).transpose(0, 2, 3, 1)  # (K, h, dh, M+1)
        vh = kv[..., d:].reshape(k, m + 1, self.h, dh).transpose(0, 2, 1, 3)  # (K, h, M+1, dh)
        s = (qh @ kh) * (1.0 / np.sqrt(dh))
        r = self.o((_softmax_rows(s) @ vh).reshape(k, d))
        y = self.out0(np.concatenate([r, hs], -1))
        np.maximum(y, 0, out=y)
        return self.out2(y)[:, 0]


class NumpyPolicy:
    """PolicyNet.encode / decide for greedy or sampled deployment, on packed team batches."""

    def __init__(self, sd: dict, config: dict):
        self.config = dict(config)
        c = self.config
        self.d, self.heads, self.clip = c["d"], c["heads"], float(c["clip"])
        lin = lambda name: _Linear(np.ascontiguousarray(sd[f"{name}.weight"].T), sd[f"{name}.bias"])
        self.embed = lin("encoder.embed")
        self.blocks = [_Block(sd, f"encoder.blocks.{i}.", c["heads"]) for i in range(c["layers"])]
        self.ln = (sd["encoder.ln.weight"], sd["encoder.ln.bias"])
        self.state_dec = _Block(sd, "state_dec.", c["heads"])
        self.msg_proj, self.coop_in = lin("msg_proj"), lin("coop_in")
        self.coop_dec = _Block(sd, "coop_dec.", c["heads"])
        self.null_msg = sd["null_msg"].reshape(1, -1)
        self.ptr_q, self.ptr_k = lin("ptr_q"), lin("ptr_k")
        self.msg_pos = (lin("msg_pos.0"), lin("msg_pos.2")) if c.get("message_positions") else None
        self.reader = _SlotReader(sd, c["heads"]) if c.get("slot_reader") else None

    @classmethod
    def load(cls, checkpoint: str | Path) -> "NumpyPolicy":
        return cls(*load_weights(Path(checkpoint)))

    def encode(self, items: list[tuple[np.ndarray, np.ndarray, int]]) -> list[tuple[np.ndarray, np.ndarray]]:
        """items: (features (n, 5), neighbours (n, K) with -1 padding, current index), one per robot.
        Returns per item (node features (n, d), message mu (64,)), as PolicyNet.encode."""
        sizes = [len(f) for f, _, _ in items]
        starts = np.cumsum([0] + sizes)
        x = self.embed(np.concatenate([f for f, _, _ in items]).astype(np.float32, copy=False))
        idx, cnt = _key_lists(np.concatenate([np.where(nb >= 0, nb + a, -1) for (_, nb, _), a in zip(items, starts)]))
        att = np.empty_like(x)
        for blk in self.blocks:
            q = blk.q(_layer_norm(x, *blk.ln_q))
            kv = blk.kv(_layer_norm(x, *blk.ln_kv))
            _neighbour_attention(q, kv, idx, cnt, self.heads, att)
            x = blk.feed_forward(x + blk.o(att))
        h = _layer_norm(x, *self.ln)
        cur = h[starts[:-1] + np.array([c for _, _, c in items])]  # (B, d)
        blk = self.state_dec
        q = blk.q(_layer_norm(cur, *blk.ln_q))
        kv = blk.kv(_layer_norm(h, *blk.ln_kv))
        att = np.empty_like(cur)
        for g in range(len(items)):
            a, b = starts[g], starts[g + 1]
            att[g:g + 1] = blk.attend(q[g:g + 1], kv[a:b, :self.d], kv[a:b, self.d:], None)
        dec = blk.feed_forward(cur + blk.o(att))
        mu = self.msg_proj(np.concatenate([dec, cur], -1))
        return [(h[starts[g]:starts[g + 1]], mu[g]) for g in range(len(items))]

    def decide(self, h: np.ndarray, mu: np.ndarray, slots: np.ndarray, received: np.ndarray,
               received_rel: np.ndarray | None = None, slot_rel: np.ndarray | None = None) -> np.ndarray:
        """Log-probabilities over the K action slots (-inf where ``slots`` is -1), as PolicyNet.decide.
        h (n, d) one robot's node features, mu (64,), slots (K,) node index per slot, received (M, 64),
        received_rel (M, 2) their senders' offsets from this robot / POS_SCALE_M (read when the
        policy was trained with ``message_positions``), slot_rel (K, 2) each slot's node's offset
        from this robot / POS_SCALE_M (its first two features; read with ``slot_reader``)."""
        blk = self.coop_dec
        q0 = self.coop_in(mu[None])
        keys = self.null_msg
        coop = self.coop_in(received.astype(np.float32, copy=False))  # (M, d): read by the team context and the slot reader
        if len(received):
            msgs = coop
            if self.msg_pos is not None:
                if received_rel is None or len(received_rel) != len(received):
                    raise ValueError("this policy reads where messages come from: pass received_rel, one per message")
                hid = self.msg_pos[0](received_rel.astype(np.float32, copy=False))
                np.maximum(hid, 0, out=hid)
                msgs = coop + self.msg_pos[1](hid)
            keys = np.concatenate([self.null_msg, msgs])
        kv = blk.kv(_layer_norm(keys, *blk.ln_kv))
        att = blk.attend(blk.q(_layer_norm(q0, *blk.ln_q)), kv[:, :self.d], kv[:, self.d:], None)
        f_co = blk.feed_forward(q0 + blk.o(att))  # (1, d)
        valid = slots >= 0
        k = self.ptr_k(h[np.where(valid, slots, 0)])  # (K, d)
        logits = (k @ self.ptr_q(f_co)[0]) / np.sqrt(k.shape[-1])
        if self.reader is not None:
            if slot_rel is None or len(slot_rel) != len(slots):
                raise ValueError("this policy reads messages per action slot: pass slot_rel, one per slot")
            rel = np.zeros((0, 2), np.float32) if not len(received) else received_rel.astype(np.float32, copy=False)
            logits[valid] += self.reader(h[slots[valid]], slot_rel[valid].astype(np.float32, copy=False), coop, rel)
        logits = self.clip * np.tanh(logits)
        logits = np.where(valid, logits, -np.inf)
        m = logits.max()
        return logits - (m + np.log(np.exp(logits - m).sum()))
