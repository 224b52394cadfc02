"""The learned planner: the attention policy; its message is the 64-float current-state vector.

`learned` shares only that message (256 bytes); `learned-global` also shares the belief map (the
paper's global_map variant: the observation is built on the union of shared maps). Deployment is
greedy (argmax); training samples.

Every decision runs on the NumPy forward pass (agent/inference.py): a planning process never
imports torch. A torch ``PolicyNet`` handed in (training rollouts) is converted once per weight
version, so rollouts, deployment and the tests share one inference path.
"""

from __future__ import annotations

import weakref
from pathlib import Path

import numpy as np

from agent.graph import POS_SCALE_M
from agent.inference import NumpyPolicy
from agent.planners import DEFAULT_CHECKPOINT, MESSAGE_ABLATIONS, MESSAGE_FORMATS, CheckpointError
from comms.schema import LEARNED_DIM as MESSAGE_DIM
from comms.schema import VECTOR_KINDS, Payload
from world.geometry import UNKNOWN
from agent.planners.base import PlannerBase

STALL_STEPS = 6  # decisions without a new cell ...
LOOP_MEMORY = 12  # ... and a return to a node of this many: a loop (LearnedPlanner._unstall)


def load_policy(path: str | Path | None = None) -> NumpyPolicy:
    """The policy of a checkpoint, ready for inference (a clear CheckpointError for anything else)."""
    path = Path(path or DEFAULT_CHECKPOINT)
    if not path.exists():
        raise CheckpointError(f"{path}: no policy checkpoint (train one with `bwexplore train` or pass --checkpoint)")
    try:
        return NumpyPolicy.load(path)
    except CheckpointError:
        raise  # already one line that names the file and the problem
    except Exception as exc:  # torch / numpy raise many types for foreign files
        raise CheckpointError(f"{path}: not a bwexplore policy checkpoint ({exc})") from None


class PolicyStore:
    """The policies loaded in a process, one per checkpoint file version, shared by every planner
    that names the file (the weights are read-only).

    Why a store and not a dict of paths: a policy cached by its path string for the life of the
    process is served stale once the file is rewritten (a training run's ``best.pt``, a
    ``--ship-to`` copy, a test's checkpoint), and one file spelled two ways is loaded twice. A file
    here is its resolved path and its identity on disk (size, mtime_ns, inode), read before
    loading: when the identity changed, the file is loaded again and replaces the old version.
    ``save_policy`` writes a new file and renames it over the old one, so a rewrite changes the
    inode even within one tick of the file system's clock."""

    def __init__(self) -> None:
        self._loaded: dict[Path, tuple[tuple[int, int, int], NumpyPolicy]] = {}

    def get(self, path: str | Path | None = None) -> NumpyPolicy:
        """The policy of checkpoint ``path`` (default: the shipped one) as the file is now."""
        path = Path(path or DEFAULT_CHECKPOINT)
        key = path.resolve()
        try:
            st = key.stat()
        except OSError:
            return load_policy(path)  # no file: its one-line CheckpointError
        identity = (st.st_size, st.st_mtime_ns, st.st_ino)
        hit = self._loaded.get(key)
        if hit is None or hit[0] != identity:
            hit = self._loaded[key] = (identity, load_policy(path))
        return hit[1]

    def clear(self) -> None:
        """Forget every loaded policy (the next ``get`` of each file reads it again)."""
        self._loaded.clear()


POLICIES = PolicyStore()  # this process's store: what ``shared_policy`` reads


def shared_policy(path: str | Path | None = None) -> NumpyPolicy:
    """The process's one loaded network of checkpoint ``path``, shared by every robot planner in
    it, reloaded when the file changed on disk (``PolicyStore``)."""
    return POLICIES.get(path)


_FROM_TORCH: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()  # torch net -> (versions, NumpyPolicy)


def _numpy_of(net) -> NumpyPolicy:
    """A torch PolicyNet's weights as a NumpyPolicy, converted again only when a parameter changed
    (torch counts in-place updates per tensor: an optimiser step bumps ``_version``)."""
    if isinstance(net, NumpyPolicy):
        return net
    state = net.state_dict()
    version = tuple(t._version for t in state.values())
    hit = _FROM_TORCH.get(net)
    if hit is None or hit[0] != version:
        pol = NumpyPolicy({k: v.detach().cpu().numpy().astype(np.float32) for k, v in state.items()},
                          net.config.to_dict())
        _FROM_TORCH[net] = hit = (version, pol)
    return hit[1]


class LearnedPlanner(PlannerBase):
    name = "learned"
    shares_map = False
    batches_team = True

    def __init__(self, net=None, checkpoint: str | Path | None = None, sample: bool = False,
                 share_map: bool = False, message_ablation: str | None = None, message_format: str = "f32"):
        """``net``: a NumpyPolicy or a torch PolicyNet (training); default the checkpoint's policy."""
        if message_ablation not in (None, *MESSAGE_ABLATIONS):
            raise ValueError(f"message ablation must be one of {MESSAGE_ABLATIONS}, got {message_ablation!r}")
        self.net = _numpy_of(net) if net is not None else shared_policy(checkpoint)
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
        self._cache = None  # (observation, node features, state vector) of this step's encoder pass
        self._last_mu: np.ndarray | None = None  # the state vector of the last decision: the next message
        self.ablation_rng = np.random.default_rng(seed + 1)  # its own stream: sampling stays as without ablation
        self.encoder_passes = 0  # one per step: compose encodes, decide reuses it (tested)
        self.cycles_broken = 0
        self._history: list[tuple[int, int, int]] = []  # (step, lattice node, known cells) of its last decisions
        self._recovery: tuple[int, int] | None = None  # (goal lattice node, known cells when it began)
        self.recoveries = 0

    def events(self) -> dict[str, int]:
        """How often the loop rules overrode the policy (``_break_cycle``, ``_unstall``): a reader
        of a run's summary can see how much of a learned run the rules steered."""
        return {"cycles_broken": self.cycles_broken, "recoveries": self.recoveries}

    @classmethod
    def prepare_team(cls, planners: list["LearnedPlanner"], observations: list) -> None:
        """In-process teams: one packed encoder pass for every robot's observation of this step
        (instead of one pass per robot); each planner's decide then uses its part."""
        by_net: dict[int, list[int]] = {}
        for k, p in enumerate(planners):
            by_net.setdefault(id(p.net), []).append(k)
        for ks in by_net.values():
            if len(ks) < 2:
                continue
            out = planners[ks[0]].net.encode([_item(observations[k]) for k in ks])
            for k, (h, mu) in zip(ks, out):
                planners[k]._cache = (observations[k], h, mu)
                planners[k].encoder_passes += 1

    def _encode(self, obs) -> None:
        h, mu = self.net.encode([_item(obs)])[0]
        self._cache = (obs, h, mu)
        self.encoder_passes += 1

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

    def note_observation(self, obs) -> None:
        """The step's waypoint was chosen for this robot: keep the state vector for the next message."""
        if self._cache is None or self._cache[0] is not obs:
            self._encode(obs)
        self._last_mu = self._cache[2].copy()

    def decide(self, obs, inbox, view) -> int:
        if self._cache is None or self._cache[0] is not obs:
            self._encode(obs)  # decide without compose (e.g. a caller that drives decide alone)
        _, h, mu = self._cache
        self._last_mu = mu.copy()
        heard = [m for m in inbox if m.kind in VECTOR_KINDS and m.sender != self.robot]
        vecs = np.array([m.vector() for m in heard], np.float32).reshape(-1, MESSAGE_DIM)
        # where each vector comes from (kept by every ablation): the header's node, the one the
        # receiver marks as the sender's (training reads offsets back from those marks), from here;
        # its (x, y) only for a node outside the lattice (compact formats carry x, y as float16)
        rel = (np.array([_header_xy(m, view) for m in heard], np.float32).reshape(-1, 2)
               - obs.xy[obs.current].astype(np.float32)) / np.float32(POS_SCALE_M)
        slots = action_slots(obs)
        logp = self.net.decide(h, mu, slots, self._ablate(vecs), rel, slot_offsets(obs.features, slots))
        if self.sample:
            p = np.exp(logp - logp.max())
            p /= p.sum()
            slot = int(self.rng.choice(len(p), p=p))
        else:
            slot = int(np.argmax(logp))
        row = obs.neighbours[obs.current]
        return self._leave_loops(obs, view, int(obs.node_ids[row[slot]]))

    def _leave_loops(self, obs, view, target: int) -> int:
        """The policy's choice, unless it keeps the robot in a loop (``_break_cycle``, ``_unstall``);
        both read the robot's last decisions, kept here once per decision."""
        here = int(obs.node_ids[obs.current])
        known = int(np.count_nonzero(view.belief != UNKNOWN)) if view is not None else -1
        hist = [h for h in self._history if h[0] >= obs.step - LOOP_MEMORY]
        self._history = [*hist, (obs.step, here, known)]
        return self._unstall(obs, hist, here, known, self._break_cycle(obs, hist, here, target))

    def _unstall(self, obs, hist: list[tuple[int, int, int]], here: int, known: int, target: int) -> int:
        """Longer loops than two nodes (seen: three robots circling ~10 nodes with a period of 20
        steps for 90 steps, the team's coverage flat): when the robot's belief gained no cell in
        its last STALL_STEPS decisions and the policy would go to a node it stood on in its last
        LOOP_MEMORY ones, it follows the shortest path to the nearest node that still has utility
        until it gets there, that utility is gone, or it senses something new (``known``: the
        belief's known cells, -1 without a view: no stall can be seen)."""
        if known < 0:
            return target
        if self._recovery is not None:
            goal, known_then = self._recovery
            step = _first_step_towards(obs, goal)
            if step is not None and known == known_then:
                return step
            self._recovery = None
        recent = [h for h in hist if h[0] >= obs.step - STALL_STEPS]
        stalled = (len(recent) >= STALL_STEPS and recent[0][2] == known
                   and target in {n for _, n, _ in hist})
        if not stalled:
            return target
        goal = _nearest_utility(obs)
        step = None if goal is None else _first_step_towards(obs, goal)
        if step is None:
            return target
        self._recovery = (goal, known)
        self.recoveries += 1
        return step

    def _break_cycle(self, obs, hist: list[tuple[int, int, int]], here: int, target: int) -> int:
        """A memoryless policy can settle into a two-node cycle (A, B, A, then B again) between
        nodes it already stood on (their utility reads 0). Seen on held-out
        maps: a team one cell short of the coverage goal swinging between node pairs for 100 steps.
        The second swing to B instead takes the first step towards the nearest node that still has
        utility (what the guidepost feature marks); without one, the policy's choice stands."""
        cycling = (target != here and len(hist) >= 2 and hist[-2][:2] == (obs.step - 2, here)
                   and hist[-1][:2] == (obs.step - 1, target))
        if not cycling:
            return target
        step = _first_step_to_nearest_utility(obs)
        if step is None or step == target:
            return target
        self.cycles_broken += 1
        return step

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


def _nearest_utility(obs) -> int | None:
    """The lattice node of the nearest node (by path) that still has utility, other than here."""
    n = obs.n_real
    cand = np.flatnonzero((obs.utility[:n] > 0) & np.isfinite(obs.dist_m[:n]))
    cand = cand[cand != obs.current]
    return None if len(cand) == 0 else int(obs.node_ids[cand[np.argmin(obs.dist_m[cand])]])


def _first_step_towards(obs, goal: int) -> int | None:
    """The lattice node one step along the shortest path to lattice node ``goal``; None when the
    goal is here, not in this observation's graph, unreachable, or has no utility left."""
    hit = np.flatnonzero(obs.node_ids[:obs.n_real] == goal)
    if len(hit) == 0 or int(hit[0]) == obs.current or obs.utility[hit[0]] <= 0 or not np.isfinite(obs.dist_m[hit[0]]):
        return None
    return int(obs.node_ids[obs.path_to(int(hit[0]))[1]])  # the path's first node after here


def _first_step_to_nearest_utility(obs) -> int | None:
    """The lattice node one step along the shortest path to the nearest node with utility left."""
    goal = _nearest_utility(obs)
    return None if goal is None else _first_step_towards(obs, goal)


def _header_xy(m, view) -> tuple[float, float]:
    """A message's sender position (metres): its header node's, else its header (x, y)."""
    if view is not None and 0 <= m.node < len(view.node_xy):
        return tuple(view.node_xy[m.node])
    return m.x, m.y


def _item(obs) -> tuple[np.ndarray, np.ndarray, int]:
    return obs.features, obs.neighbours, obs.current


def slot_offsets(features: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """(K, 2): each action slot's node's offset from the robot / POS_SCALE_M (its first two
    ``features``; zeros for unused slots), what a policy with a slot reader places messages against."""
    return np.where((slots >= 0)[:, None], features[np.maximum(slots, 0), :2], 0).astype(np.float32)


def action_slots(obs) -> np.ndarray:
    """The action slots as networks.collate numbers them: the current node's valid neighbours in
    order, -1 after them."""
    row = obs.neighbours[obs.current]
    ok = row[row >= 0]
    slots = np.full(len(row), -1, np.int64)
    slots[:len(ok)] = ok
    return slots
