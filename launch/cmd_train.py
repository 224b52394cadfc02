"""`bwexplore train`: imitation (BC + DAgger) and SAC fine-tuning of the learned planner. Its options
are the fields of ``ImitationConfig`` and the SAC-only fields of ``SACConfig``, declared there."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from agent.training.config import ImitationConfig, SACConfig
from comms.spec import SpecError, check_fields, opt
from launch.command import console, user_errors
from launch.spec import takes


@dataclass(frozen=True)
class NetOptions:
    """The network's architecture options a run starts from (an --init checkpoint must match)."""

    layers: int = opt(6, flag="--layers", lo=1, help="Encoder layers (paper: 6).")
    message_positions: bool = opt(False, flag="--message-positions",
                                  help="imitation: a received message's key also holds its sender's position relative "
                                       "to the receiver (from the header; added to a policy given with --init at zero, "
                                       "so it starts deciding as that one).")
    slot_reader: bool = opt(False, flag="--slot-reader",
                            help="imitation (with --message-positions): each action slot also reads the received "
                                 "messages, keyed by where their senders stand from the slot, into a bonus on its logit "
                                 "(added to a policy given with --init at zero).")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.slot_reader and not self.message_positions:
            raise SpecError("--slot-reader places messages where their senders stand: pass --message-positions too")


@dataclass(frozen=True)
class TrainSettings:
    mode: str = opt("imitation", flag="--mode", choices=("imitation", "sac"),
                    help="imitation (BC + DAgger from the mTSP expert, or from --teacher) or sac (fine-tune with the "
                         "privileged critic).")
    imitation: ImitationConfig = field(default_factory=ImitationConfig)  # also the settings both modes share
    sac: SACConfig = field(default_factory=SACConfig)  # its SAC-only fields
    net: NetOptions = field(default_factory=NetOptions)

    def __post_init__(self) -> None:
        check_fields(self)

    def sac_config(self) -> SACConfig:
        """The SAC run: its own fields, and the shared ones (out, maps, team, seed, lr, ...) from the flags."""
        from agent.networks import NetConfig

        c = self.imitation
        return replace(self.sac, out=c.out, init=c.init, maps=c.maps, robots=c.robots, seed=c.seed,
                       batch_teams=c.batch_teams, lr=c.lr, detach_messages=c.detach_messages, workers=c.workers,
                       ray_address=c.ray_address, net=NetConfig(layers=self.net.layers).to_dict())

    def imitation_config(self) -> ImitationConfig:
        from agent.networks import NetConfig

        c = self.imitation
        return replace(c, net=NetConfig(layers=self.net.layers, intent_head=c.intent_weight > 0,
                                        coverage_head=c.coverage_weight > 0, message_positions=self.net.message_positions,
                                        slot_reader=self.net.slot_reader).to_dict())


def check_init(c: ImitationConfig, net: NetOptions) -> None:
    """The network to fine-tune must hold the policy (checked now, not after loading data)."""
    from agent.checkpoint import read_checkpoint

    try:
        given = read_checkpoint(c.init).get("net_config") or {}
    except Exception as exc:  # noqa: BLE001 -- any unreadable file
        raise SpecError(f"--init {c.init}: not a policy checkpoint ({exc})") from None
    if given.get("layers", 6) != net.layers:
        raise SpecError(f"--init {c.init} has {given.get('layers')} encoder layers: pass --layers {given.get('layers')}")
    if given.get("message_positions") and not net.message_positions:
        raise SpecError(f"--init {c.init} reads message positions: pass --message-positions too")
    if given.get("slot_reader") and not net.slot_reader:
        raise SpecError(f"--init {c.init} reads messages per action slot: pass --slot-reader too")


@user_errors
@takes(TrainSettings, into="t")
def train(t: TrainSettings) -> None:
    """Train the learned planner: imitation of the map-sharing mTSP expert or a --teacher policy (BC, then DAgger), then
    optionally SAC with a privileged critic. Resumable: rerun the same command to continue."""
    c, net = t.imitation, t.net
    c.preflight()
    if t.mode == "sac":
        from agent.training.sac import train_sac

        if c.init is not None and (net.layers != 6 or net.message_positions or net.slot_reader):
            console.print("note: sac takes the network's architecture from --init (from its own checkpoint when it resumes); "
                          "--layers, --message-positions and --slot-reader are ignored")
        elif net.message_positions or net.slot_reader:
            console.print("note: sac from random weights builds the paper's network; --message-positions and --slot-reader "
                          "are ignored (fine-tune a policy that has them with --init)")
        if c.teacher is not None or c.intent_weight or c.intent_ahead or c.coverage_weight or c.soft_weight:
            console.print("note: --teacher and the imitation losses (--intent-weight, --intent-ahead, --coverage-weight, "
                          "--soft-weight) are for imitation; sac ignores them")
        train_sac(t.sac_config())
        return
    if t.sac != SACConfig():
        console.print("note: --updates, --critic-warmup, --critic-lr and --fresh-critics are for --mode sac; imitation "
                      "ignores them")
    if c.init is not None:
        check_init(c, net)
    from agent.training.imitation import ImitationTrainer

    ImitationTrainer(t.imitation_config()).run()
