"""The training runs' settings, apart from the training code (no torch here: the command line
builds its options from these fields without loading the learner). Each field is declared once
with its flag (``comms.spec.opt``) and checked on construction."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from comms.spec import SpecError, check_fields, opt


def _paper_net() -> dict:
    from agent.networks import NetConfig

    return NetConfig().to_dict()


def _list_of(kind: type, flag: str, example: str):
    """A comma-separated flag value (or a sequence) -> a tuple of ``kind``; one line naming the flag."""
    def parse(text) -> tuple:
        items = text if isinstance(text, (tuple, list)) else str(text).split(",")
        try:
            return tuple(kind(v) for v in items)
        except ValueError:
            raise SpecError(f"{flag} takes {kind.__name__} values, comma separated, e.g. {example}; got {text!r}") from None
    return parse


_ints = _list_of(int, "--episodes", "120,60")
_floats = _list_of(float, "--betas", "1,0.5,0")


def _names(text) -> tuple[str, ...]:
    if isinstance(text, (tuple, list)):
        return tuple(str(v) for v in text)
    return tuple(v for v in str(text).replace(",", " ").split())


def _joined(values) -> str:
    return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)


def _text(v):
    return None if v is None else str(v)


@dataclass
class ImitationConfig:
    """The settings of an imitation run, each declared once with its flag (``bwexplore train``
    derives its options from them) and checked on construction."""

    out: str = opt("runs/train", flag="--out", cli_type=Path, parse=_text,
                   help="Run folder: ckpt.pt (resume), best.pt, data/, metrics.csv, curve.png.")
    maps: str | None = opt(None, flag="--maps", cli_type=Path, parse=_text,
                           help="Folder of training maps: the paper's PNGs and/or map_server YAMLs (e.g. from `maps "
                                "generate --style office`); default: generated dungeons.")
    robots: int = opt(4, flag="--robots", lo=1, help="Robots per training episode (the smallest, with --robots-max).")
    robots_max: int | None = opt(None, flag="--robots-max", lo=1,
                                 help="Draw each episode's team size from --robots..this (e.g. 3..8: one policy for N = 4 and 8).")
    intent_weight: float = opt(0.0, flag="--intent-weight", lo=0,
                               help="Auxiliary loss weight (> 0 adds a head): each message must predict its sender's "
                                    "target direction.")
    intent_ahead: int = opt(0, flag="--intent-ahead", lo=0, unit="steps",
                            help="With --intent-weight, the target of the intent loss is where the sender stands this many "
                                 "steps later (hindsight, from the rollout), not the expert's target. 0: the expert's.")
    coverage_weight: float = opt(0.0, flag="--coverage-weight", lo=0,
                                 help="Auxiliary loss weight (> 0 adds a head): from the messages a robot received, predict "
                                      "at which of the nodes where it still sees utility some remains for the team "
                                      "(privileged: the union map).")
    seed: int = opt(0, flag="--seed", help="Training seed: maps drawn, start nodes, rollouts, initial weights.")
    iterations: int = opt(6, flag="--iterations", lo=1,
                          help="DAgger iterations (iteration 0 = behaviour cloning on expert rollouts).")
    episodes_per_iter: tuple[int, ...] = opt((120, 60), flag="--episodes", cli_type=str, parse=_ints, show=_joined, lo=1,
                                             help="Episodes collected per iteration, comma separated (the last repeats).")
    betas: tuple[float, ...] = opt((1.0, 0.5, 0.3, 0.2, 0.1, 0.0), flag="--betas", cli_type=str, parse=_floats,
                                   show=_joined, lo=0, hi=1,
                                   help="Probability the expert drives, per iteration, comma separated (the last repeats).")
    epochs_per_iter: int = opt(3, flag="--epochs", lo=1, help="Passes over the aggregated data after each collection.")
    batches_per_iter: int | None = opt(None, flag="--batches-per-iter", lo=1,
                                       help="Cap on gradient updates per DAgger iteration (data keeps growing).")
    batch_teams: int = opt(16, flag="--batch-teams", lo=1, help="Team steps per batch (x robots graphs).")
    lr: float = opt(3e-4, flag="--lr", lo=0, lo_open=True, help="Adam learning rate.")
    detach_messages: bool = opt(False, flag="--detach-messages",
                                help="Stop gradients at the messages (the original code's choice).")
    link_drop: float = opt(0.2, flag="--link-drop", lo=0, hi=1, hi_open=True,
                           help="Training-time probability of dropping a team mate's message, in [0, 1).")
    message_format: str = opt("f32", flag="--message-format", choices=("f32", "f16", "q8", "q4"),
                              help="Quantisation-aware training: receivers hear the team's vectors as f16, q8 or q4 decodes "
                                   "them (straight-through gradients), as deployed with the same --message-format.")
    eval_maps: int = opt(6, flag="--eval-maps", lo=1,
                         help="Held-out generated dungeons (seeds 8000+) each iteration's greedy evaluation runs, at each "
                              "end of the team-size range.")
    max_steps: int = 128
    workers: int = opt(2, flag="--workers", lo=0, help="Ray rollout actors (0 = rollouts in this process, no Ray).")
    ray_address: str | None = opt(None, flag="--address",
                                  help="Join an existing Ray cluster at this address instead of starting one.")
    ship_to: str | None = opt(None, flag="--ship", cli_type=Path, parse=_text,
                              help="Copy the best policy to this file (e.g. agent/checkpoints/learned.pt).")
    device: str = opt("cpu", flag="--device",
                      help="The learner's torch device: cpu or cuda (rollouts always run on CPU cores).")
    init: str | None = opt(None, flag="--init", cli_type=Path, parse=_text,
                           help="Policy checkpoint to start from (e.g. agent/checkpoints/learned.pt); imitation then "
                                "starts with DAgger.")
    prior_data: tuple[str, ...] = opt((), flag="--prior-data", cli_type=str, parse=_names, show=_joined,
                                      help="Earlier run folders (comma separated) whose data/ shards join the aggregate, "
                                           "read only.")
    teacher: str | None = opt(None, flag="--teacher", cli_type=Path, parse=_text,
                              help="Label with this policy checkpoint run as learned-global on the team's union map instead "
                                   "of the mTSP expert (copied into --out: a resumed run keeps its teacher); with a teacher "
                                   "the intent target is the node the teacher moves the robot to.")
    soft_weight: float = opt(0.0, flag="--soft-weight", lo=0,
                             help="With --teacher: weight of a cross-entropy on the teacher's whole distribution over the "
                                  "robot's slots, beside its most likely choice (0 = hard labels only).")
    ema: float = opt(0.0, flag="--ema", lo=0, hi=1, hi_open=True,
                     help="Roll out, evaluate and save an exponential average of the weights with this decay per update "
                          "(e.g. 0.995; 0 = the trained weights).")
    net: dict = field(default_factory=_paper_net)

    def __post_init__(self) -> None:
        self.episodes_per_iter, self.betas = tuple(self.episodes_per_iter), tuple(self.betas)
        self.prior_data = tuple(self.prior_data)
        check_fields(self)
        if self.robots_max is not None and self.robots_max < self.robots:
            raise SpecError(f"--robots-max must be >= --robots ({self.robots}), got {self.robots_max}")
        if self.intent_ahead > 0 and self.intent_weight <= 0:
            raise SpecError(f"--intent-ahead needs --intent-weight > 0, got --intent-ahead {self.intent_ahead}")
        if self.soft_weight > 0 and self.teacher is None:
            raise SpecError("--soft-weight needs a teacher (--teacher): the mTSP expert has no distribution")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise SpecError(f"--device must be cpu or cuda, got {self.device!r}")

    def preflight(self) -> None:
        """What can be checked of the inputs before Ray starts and data is collected: the map
        folder holds maps, the policies to start from or learn from load, earlier runs hold data,
        the device exists. One-line errors (``SpecError``, ``CheckpointError``, ``MapError``)."""
        if self.maps is not None:
            from world.maps import map_files

            map_files(self.maps)
        if self.device.startswith("cuda") and not __import__("torch").cuda.is_available():
            raise SpecError("--device cuda: no CUDA device here (this torch build or machine has none)")
        if self.init is not None and not Path(self.init).exists():
            raise SpecError(f"--init {self.init}: checkpoint not found")
        for run in self.prior_data:
            if not any((Path(run) / "data").glob("iter_*.pt")):
                raise SpecError(f"--prior-data {run}: no data/iter_*.pt shards in it")
            if Path(run).resolve() == Path(self.out).resolve():
                raise SpecError(f"--prior-data {run}: that is --out itself (its own shards load anyway)")
        if self.teacher is not None:
            from agent.planners import CheckpointError
            from agent.planners.learned import load_policy

            try:
                load_policy(self.teacher)
            except CheckpointError as exc:
                raise SpecError(f"--teacher {exc}") from None


@dataclass
class SACConfig:
    out: str = "runs/sac"
    init: str | None = None  # a policy checkpoint to start from (e.g. the imitation best.pt)
    maps: str | None = None
    robots: int = 4
    seed: int = 0
    updates: int = opt(200, flag="--updates", lo=1, help="sac: gradient updates in all.")
    episodes_per_round: int = 4
    updates_per_round: int = 20
    batch_teams: int = 16
    lr: float = 1e-5  # the paper's
    critic_lr: float | None = opt(None, flag="--critic-lr", lo=0, lo_open=True,
                                  help="sac: the critics' Adam learning rate (default: --lr; a critic started from the "
                                       "actor's encoder learns its values faster than 1e-5 allows).")
    gamma: float = 1.0  # the paper's (episodes are finite)
    tau: float = 0.005
    replay: int = 20000
    start_after: int = 200  # team steps in replay before updates start
    target_entropy_ratio: float = 0.3
    init_alpha: float = 0.05  # fine-tuning a cloned policy: alpha = 1 (from scratch) drowned it in entropy
    detach_messages: bool = False
    critic_warmup: int = opt(0, flag="--critic-warmup", lo=0,
                             help="sac: the first this many updates train the critics only (the actor and temperature "
                                  "wait for a critic worth following).")
    critic_from_actor: bool = opt(True, flag="--critic-from-actor", secondary="--fresh-critics",
                                  help="sac with --init: the critics' graph encoders and state decoders start as the "
                                       "actor's (same features, same lattice), or from random weights.")
    workers: int = 2
    ray_address: str | None = None
    max_steps: int = 128
    net: dict = field(default_factory=_paper_net)

    def __post_init__(self) -> None:
        check_fields(self)
