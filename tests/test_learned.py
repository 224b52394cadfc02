"""The learned planner's networks, messages, imitation data, SAC updates, checkpoints, Ray rollouts."""

from dataclasses import asdict, replace

import numpy as np
import pytest
import torch

from agent.episode import Episode, EpisodeConfig
from agent.networks import NetConfig, PolicyNet, collate, obs_item, team_messages
from agent.planners.learned import LearnedPlanner, load_policy
from comms.schema import LEARNED_BYTES, RobotMessage, decode_message
from tests.conftest import greedy_team_steps
from world.world import WorldConfig

SMALL = NetConfig(layers=2)


@pytest.fixture(scope="module")
def observations(dungeon):
    return [o for team in greedy_team_steps(dungeon, 3, 0, 6, max_steps=8) for o in team]


def test_masks_never_choose_padding_or_non_neighbours(observations):
    torch.manual_seed(0)
    net = PolicyNet(SMALL)
    g = collate([obs_item(o) for o in observations])
    assert g.feats.shape[1] == max(o.n_nodes for o in observations)  # padded to the batch's largest graph
    h, mu = net.encode(g)
    logp = net.decide(g, h, mu, torch.zeros(len(observations), 0, 64), torch.zeros(len(observations), 0, dtype=torch.bool))
    p = logp.exp()
    assert torch.allclose(p.sum(-1), torch.ones(len(observations)), atol=1e-5)
    assert (p[~g.slot_mask] == 0).all()
    for k, o in enumerate(observations):
        assert g.slot_mask[k].sum() == len(o.action_nodes())


def test_padding_does_not_change_outputs(observations):
    torch.manual_seed(1)
    net = PolicyNet(SMALL).eval()
    small = min(observations, key=lambda o: o.n_nodes)
    big = max(observations, key=lambda o: o.n_nodes)
    alone = collate([obs_item(small)])
    padded = collate([obs_item(small), obs_item(big)])
    with torch.no_grad():
        _, mu_a = net.encode(alone)
        _, mu_p = net.encode(padded)
    assert torch.allclose(mu_a[0], mu_p[0], atol=1e-5)


def test_message_is_exactly_64_float32_on_the_wire(observations):
    net = PolicyNet(SMALL).eval()
    with torch.no_grad():
        _, mu = net.encode(collate([obs_item(observations[0])]))
    m = RobotMessage.learned(0, 3, 1.0, 2.0, 5, mu[0].numpy())
    assert len(m.payload) == LEARNED_BYTES == 256
    back = decode_message(m.encode())
    assert np.array_equal(back.vector(), mu[0].numpy())


def test_permutation_invariance_and_zero_messages(observations):
    torch.manual_seed(2)
    net = PolicyNet(SMALL).eval()
    g = collate([obs_item(observations[0])])
    with torch.no_grad():
        h, mu = net.encode(g)
        msgs = torch.randn(1, 3, 64)
        ones = torch.ones(1, 3, dtype=torch.bool)
        a = net.decide(g, h, mu, msgs, ones)
        b = net.decide(g, h, mu, msgs[:, [2, 0, 1]], ones)
        none = net.decide(g, h, mu, torch.zeros(1, 0, 64), torch.zeros(1, 0, dtype=torch.bool))
        all_masked = net.decide(g, h, mu, msgs, torch.zeros(1, 3, dtype=torch.bool))
    assert torch.allclose(a, b, atol=1e-5)
    assert torch.isfinite(none[g.slot_mask]).all()
    assert torch.allclose(none, all_masked, atol=1e-6)  # every message lost == alone
    assert not torch.allclose(a, none)  # messages do matter


def test_team_messages_route_and_gradients_reach_senders(observations):
    net = PolicyNet(SMALL)
    items = [obs_item(o) for o in observations[:6]]
    g = collate(items)
    team = torch.tensor([0, 0, 0, 1, 1, 1])
    h, mu = net.encode(g)
    rec, mask, _ = team_messages(mu, team)
    assert rec.shape == (6, 2, 64) and mask.all()
    assert torch.allclose(rec[0], mu[[1, 2]])
    logp = net.decide(g, h, mu, rec, mask)
    logp[0, 0].backward()  # robot 0's decision ...
    grads = net.msg_proj.weight.grad
    assert grads is not None and grads.abs().sum() > 0  # ... trains the message layer through robots 1, 2


def test_checkpoint_round_trip_and_planner(tmp_path, dungeon):
    # random weights, but the same ones every run: under some (seeds 0 and 7 of 12) both robots choose
    # to stay, and three idle steps end the episode as nothing_left at step 4 (this test's rare failure)
    torch.manual_seed(1)
    net = PolicyNet(SMALL)
    path = tmp_path / "p.pt"
    torch.save({"policy": net.state_dict(), "net_config": SMALL.to_dict()}, path)
    back = load_policy(path)  # the NumPy policy every planner runs (weights read with torch once)
    assert back.config == SMALL.to_dict()
    assert np.array_equal(back.embed.w, net.encoder.embed.weight.detach().numpy().T)
    ep = Episode(dungeon, lambda i: LearnedPlanner(back), EpisodeConfig(n_robots=2, seed=0, world=WorldConfig(max_steps=5)))
    s = ep.run()
    one = len(RobotMessage.learned(0, 0, 0.0, 0.0, 0, np.zeros(64)).encode())
    first = len(RobotMessage(0, 0, 0.0, 0.0, 0).encode())  # step 0: position only (no decision yet)
    assert s["steps"] == 5
    assert all(abs(b - (4 * one + first)) <= 5 * 8 for b in s["upload_bytes"])  # 256-byte vector + small header
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"nope")
    from agent.planners import CheckpointError

    with pytest.raises(CheckpointError):
        load_policy(bad)


def test_imitation_labels_follow_the_expert_and_train(dungeon):
    from agent.training.imitation import ImitationConfig, batch_loss, rollout

    cfg = ImitationConfig(robots=3, max_steps=30, net=SMALL.to_dict())
    samples, info = rollout(None, cfg, 3, 1, 1.0)
    assert info["steps"] == len(samples) and len(samples) > 3
    for s in samples:
        for nb, c, y in zip(s["neigh"], s["current"], s["label"]):
            assert 0 <= y < (nb[c] >= 0).sum()
    torch.manual_seed(0)
    net = PolicyNet(SMALL)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    rng = np.random.default_rng(0)
    first = batch_loss(net, samples[:8], False, 0.0, rng)[0].item()
    for _ in range(25):
        loss, _ = batch_loss(net, samples[:8], False, 0.0, rng)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first


def test_policy_teacher_labels_the_slot_of_the_node_it_moves_each_robot_to(dungeon):
    """The learned-global teacher (the shipped weights on the union belief, every robot hearing the
    others' vectors from where they stand) moves each robot one graph step: the same choice as the
    torch network's on the union observations, messages routed by ``team_messages``; the label is
    that node's slot whenever the robot's own graph has it."""
    from agent.expert import PolicyTeacher
    from agent.graph import POS_SCALE_M
    from agent.planners import DEFAULT_CHECKPOINT
    from agent.planners.greedy import GreedyPlanner

    blob = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=False)
    net = PolicyNet(NetConfig(**blob["net_config"])).eval()
    net.load_state_dict(blob["policy"])
    ep = Episode(dungeon, lambda i: GreedyPlanner(), EpisodeConfig(n_robots=4, seed=2, world=WorldConfig(max_steps=30)))
    teacher = PolicyTeacher(ep.world.lattice, ep.world.config.utility_radius_m, load_policy(DEFAULT_CHECKPOINT))
    checked = soft_checked = 0
    for _ in range(10):  # steps where the offsets' sign changes 4 of the 40 choices (a flipped sign fails)
        ep.step()
        nodes = {i: ep.world.nodes[i] for i in range(4)}
        obs = {i: r.observe() for i, r in enumerate(ep.robots)}
        teacher.absorb([r.belief.grid for r in ep.robots])
        labels = teacher.labels(nodes, obs)
        union = [teacher.graph.observe(i, 0, nodes[i], nodes, visited=teacher.visited) for i in range(4)]
        with torch.no_grad():
            g = collate([obs_item(u) for u in union])
            h, mu = net.encode(g)
            pos = torch.from_numpy(ep.world.node_xy[[nodes[i] for i in range(4)]].astype(np.float32) / POS_SCALE_M)
            rec, mask, rel = team_messages(mu, torch.zeros(4, dtype=torch.long), None, pos)
            logp = net.decide(g, h, mu, rec, mask, rel)
            choice = logp.argmax(-1)
        for i, o in obs.items():
            acts = o.node_ids[o.action_nodes()]
            assert 0 <= labels[i] < len(acts)
            target = teacher.last_targets[i]
            assert target == union[i].node_ids[union[i].action_nodes()[int(choice[i])]]
            if target in acts:
                assert acts[labels[i]] == target
                checked += 1
            # the soft label: the teacher's distribution, each node's probability on the slot of that node
            soft = teacher.last_soft[i]
            assert soft.shape == (len(acts),) and abs(soft.sum() - 1) < 1e-5
            u_acts = union[i].node_ids[union[i].action_nodes()]
            p = logp[i, :len(u_acts)].exp().numpy()
            if all(n in acts for n, q in zip(u_acts, p) if q >= teacher.min_prob):
                ref = np.zeros(len(acts))
                for n, q in zip(u_acts, p):
                    if q >= teacher.min_prob:
                        ref[list(acts).index(n)] += q
                assert np.allclose(soft, ref / ref.sum(), atol=1e-4)
                soft_checked += 1
    assert checked >= 12 and soft_checked >= 12


def test_teacher_rollouts_store_soft_labels_and_the_loss_reads_each_robot_s_own(dungeon):
    """A teacher-labelled sample holds each robot's soft label (over its own valid slots, summing to
    1, its hard label among the likely ones), and the soft loss is the cross-entropy of each robot's
    own row: recomputed here from the network's log-probabilities."""
    from agent.planners import DEFAULT_CHECKPOINT
    from agent.training.imitation import ImitationConfig, batch_loss, rollout, team_logp

    cfg = ImitationConfig(robots=3, max_steps=6, teacher=str(DEFAULT_CHECKPOINT), net=SMALL.to_dict())
    samples, _ = rollout(None, cfg, 3, 1, 1.0)
    for s in samples:
        for nb, c, y, q in zip(s["neigh"], s["current"], s["label"], s["soft"]):
            assert q.shape == ((nb[c] >= 0).sum(),) and abs(q.sum() - 1) < 1e-5 and q[y] > 0
    torch.manual_seed(0)
    net = PolicyNet(SMALL)
    stats: dict = {}
    batch_loss(net, samples[:4], False, 0.0, np.random.default_rng(0), stats=stats, soft_weight=1.0)
    logp = team_logp(net, samples[:4], False, None, None)[0].detach()
    qs = [q for s in samples[:4] for q in s["soft"]]
    ref = -np.mean([float((torch.from_numpy(q) * logp[r, :len(q)]).sum()) for r, q in enumerate(qs)])
    assert abs(stats["soft_ce"] - ref) < 1e-4


@pytest.fixture(scope="module")
def small_maps(tmp_path_factory):
    """A training map folder of one 50 m dungeon (125 x 125 cells): the critics read the whole
    ground-truth graph, and on a 100 m map their attention made each SAC update a second or more."""
    from world.maps import generate_dungeon

    folder = tmp_path_factory.mktemp("small_maps")
    generate_dungeon(1, size_m=50).to_paper_png(folder / "small.png")
    return str(folder)


def test_sac_updates_reduce_critic_loss(small_maps):
    from agent.training.sac import SACConfig, SACLearner, SACWorker

    cfg = SACConfig(robots=2, max_steps=8, lr=3e-4, net=SMALL.to_dict(), workers=0, maps=small_maps)
    torch.manual_seed(0)  # the worker's sampling policy: the same transitions every run
    trans, info = SACWorker(asdict(cfg)).collect([(0, 1)])[0]
    assert len(trans) == info["steps"]
    torch.manual_seed(0)
    learner = SACLearner(cfg)
    before = learner.critic_loss(trans)
    for _ in range(15):  # seeded: 0.25x the loss after 15 updates (0.10x after 30), against 0.5x asked
        learner.update(trans)
    assert learner.critic_loss(trans) < 0.5 * before


def test_sac_critic_warmup_trains_the_critics_only_and_starts_them_from_the_actor(tmp_path):
    from agent.training.sac import SACConfig, SACLearner, SACWorker

    torch.manual_seed(0)
    init = tmp_path / "init.pt"
    torch.save({"policy": PolicyNet(SMALL).state_dict(), "net_config": SMALL.to_dict()}, init)
    cfg = SACConfig(robots=2, max_steps=6, lr=3e-4, net=SMALL.to_dict(), workers=0, init=str(init))
    trans, _ = SACWorker(asdict(cfg)).collect([(0, 1)])[0]
    learner = SACLearner(cfg)
    actor0 = {k: v.clone() for k, v in learner.actor.state_dict().items()}
    for q in (learner.q1, learner.q2):  # the critics' trunks are the actor's
        for k, v in q.encoder.state_dict().items():
            assert torch.equal(v, actor0[f"encoder.{k}"])
        for k, v in q.state_dec.state_dict().items():
            assert torch.equal(v, actor0[f"state_dec.{k}"])
    scratch = SACLearner(replace(cfg, critic_from_actor=False))
    assert not torch.equal(scratch.q1.encoder.embed.weight, actor0["encoder.embed.weight"])
    alpha0, q0, qt0 = learner.log_alpha.item(), learner.q1.head[0].weight.clone(), learner.q1_t.head[0].weight.clone()
    stats = learner.update(trans, actor=False)
    assert all(torch.equal(v, actor0[k]) for k, v in learner.actor.state_dict().items())
    assert learner.log_alpha.item() == alpha0 and not torch.equal(q0, learner.q1.head[0].weight)
    assert not torch.equal(qt0, learner.q1_t.head[0].weight)  # the targets follow the critics
    assert np.isfinite(stats["loss_q"]) and "loss_pi" not in stats
    learner.update(trans)  # after the warm-up the actor moves too
    assert any(not torch.equal(v, actor0[k]) for k, v in learner.actor.state_dict().items())


def test_sac_run_writes_a_metrics_table_whose_rows_match_its_header(tmp_path):
    """Rounds before the updates start have no losses: their row still has the columns (blank),
    else the header (written from the first row) would not name the later rows' values. Resumed
    with another discount, the run stops (checked to fail with the check off)."""
    import csv

    from agent.training.sac import UPDATE_STATS, SACConfig, train_sac

    cfg = SACConfig(out=str(tmp_path / "sac"), robots=2, max_steps=5, updates=2, episodes_per_round=1,
                    updates_per_round=2, start_after=6, batch_teams=2, net=SMALL.to_dict(), workers=0)
    train_sac(cfg)
    with open(tmp_path / "sac" / "metrics.csv") as f:
        header = next(csv.reader(f))
        rows = list(csv.reader(f))
    assert set(UPDATE_STATS) <= set(header) and len(rows) >= 2
    assert all(len(r) == len(header) for r in rows)
    loss = [r[header.index("loss_q")] for r in rows]
    assert loss[0] == "" and loss[-1] != ""
    from agent.planners import CheckpointError

    with pytest.raises(CheckpointError, match="trained with gamma 1.0 "):  # resumed as another run: refused
        train_sac(replace(cfg, gamma=0.9))


class _EchoWorker:
    """A stand-in rollout worker: each job back with the weights it ran under and the call's args."""

    def __init__(self, cfg_dict: dict):
        self.weights = None

    def set_weights(self, state: dict) -> None:
        self.weights = state["w"]

    def collect(self, jobs: list, *args) -> list:
        return [(job, self.weights, args) for job in jobs]


def test_an_in_process_rollout_pool_runs_its_jobs_in_order():
    from agent.training.common import RolloutPool

    pool = RolloutPool(_EchoWorker, {}, workers=0)
    pool.set_weights({"w": 3})
    want = [(j, 3, (True,)) for j in "abc"]
    assert pool.map(list("abc"), True) == want
    assert pool.map(list("abc"), True, desc="rollouts") == want  # one job at a time under a progress bar
    pool.close()


def test_tiny_ray_rollout():
    """Two Ray actors hold the weights sent, run jobs[k::2] each, and their results come back
    worker by worker (the order training has always stored its data in): the in-process pool's
    results for the same jobs, in that order. A pool that started Ray ends it."""
    ray = pytest.importorskip("ray")
    from agent.training.common import RolloutPool
    from agent.training.imitation import ImitationConfig, RolloutWorker

    cfg = ImitationConfig(robots=2, max_steps=6, net=SMALL.to_dict())
    state = PolicyNet(SMALL).state_dict()
    jobs = [(5, 2, 0.5, True), (6, 3, 0.5, True), (7, 4, 0.5, True)]
    local = RolloutPool(RolloutWorker, asdict(cfg), workers=0)
    local.set_weights(state)
    want = local.map(jobs, True)
    pool = RolloutPool(RolloutWorker, asdict(cfg), workers=2)
    try:
        pool.set_weights(state)
        got = pool.map(jobs, True)
    finally:
        pool.close()
    assert not ray.is_initialized()
    assert [info for _, info in got] == [want[k][1] for k in (0, 2, 1)]
    assert [info["map"] for _, info in got] == [5, 7, 6]
    (samples, info) = got[0]
    assert info["steps"] == len(samples) <= 6 and len(samples[0]["label"]) == 2


def test_deployed_messages_equal_the_ones_training_recomputes(dungeon):
    """A robot's message is the state vector of its last decision, computed from the very
    observation imitation stores for that decision, so the learner's recomputed messages
    (team_logp encodes each sample's "msg" observations) are the deployed ones; and the encoder runs
    once per robot per step, on the step's one observation (built after receiving)."""
    from agent.training.imitation import ImitationConfig, rollout

    torch.manual_seed(0)
    net = PolicyNet(SMALL).eval()
    ep = Episode(dungeon, lambda i: LearnedPlanner(net), EpisodeConfig(n_robots=3, seed=0, world=WorldConfig(max_steps=6)))
    steps = []

    def choose(ep, obs, latest):
        # what rollout stores per team step, and what each robot put on the air this step
        sent = [decode_message(ep.robots[i].sent.encode()) for i in sorted(obs)]
        steps.append(([(obs[i].features, obs[i].neighbours.astype(np.int16), obs[i].current) for i in sorted(obs)],
                      [m.vector() if m.kind == "learned" else None for m in sent]))
        return {}

    ep.run(choose=choose)
    assert len(steps) == ep.world.step_count > 1
    assert steps[0][1] == [None] * 3  # before the first decision: positions only
    for (stored, _), (_, sent) in zip(steps, steps[1:]):
        g = collate([(f, nb.astype(np.int64), c) for f, nb, c in stored])  # as team_logp batches them
        with torch.no_grad():
            _, mu = net.encode(g)
        assert np.allclose(mu.numpy(), np.stack(sent), atol=1e-5)
    assert [r.planner.encoder_passes for r in ep.robots] == [ep.world.step_count] * 3
    assert [r.observation_builds for r in ep.robots] == [ep.world.step_count] * 3
    # and rollout stores, per sample, the observation each robot's message came from
    samples, _ = rollout(net, ImitationConfig(robots=3, max_steps=5, net=SMALL.to_dict()), -3, 1, 0.0)
    assert samples[0]["msg"] == [None] * 3
    for a, b in zip(samples, samples[1:]):
        assert all(np.array_equal(m[0], f) for m, f in zip(b["msg"], a["feats"]))


def test_message_ablation_zeroes_or_swaps_what_the_receiver_hears():
    torch.manual_seed(0)
    net = PolicyNet(SMALL).eval()
    vecs = np.arange(3 * 64, dtype=np.float32).reshape(3, 64)
    zero, shuffle, plain = (LearnedPlanner(net, message_ablation=a) for a in ("zero", "shuffle", None))
    for p in (zero, shuffle, plain):
        p.reset(0, 4, seed=1)
    assert not zero._ablate(vecs).any()
    sh = shuffle._ablate(vecs)
    assert all(not np.array_equal(sh[k], vecs[k]) for k in range(3))  # every sender's vector moved
    assert sorted(map(tuple, sh)) == sorted(map(tuple, vecs))  # ... to another sender
    assert np.array_equal(plain._ablate(vecs), vecs)
    with pytest.raises(ValueError):
        LearnedPlanner(net, message_ablation="half")


def test_one_batched_team_pass_gives_the_same_decisions(dungeon):
    """In-process, the team's encoders run as one packed forward; decisions equal the per-robot path
    (the distributed runtime's), for fixed seeds."""
    for seed in (0, 1):
        runs = []
        for batch in (False, True):
            ep = Episode(dungeon, lambda i: LearnedPlanner(load_policy()), EpisodeConfig(
                n_robots=4, seed=seed, world=WorldConfig(max_steps=15)), batch_team=batch)
            runs.append((ep.run()["trajectories"], [r.planner.encoder_passes for r in ep.robots], ep.world.step_count))
        assert runs[0][0] == runs[1][0]
        assert runs[1][1] == [runs[1][2]] * 4  # still one encoder pass per robot per step


def test_gpu_training_script_runs_its_tiny_cpu_path(tmp_path):
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = os.environ | {"PATH": os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", "")}
    r = subprocess.run(["bash", os.path.join(root, "tools", "train_gpu.sh"), str(tmp_path / "gpu"), "--tiny"],
                       capture_output=True, text=True, timeout=600, cwd=root, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    for f in ("best.pt", "metrics.csv", "curve.png", "policies/iter_000.pt"):
        assert (tmp_path / "gpu" / f).exists(), f
    load_policy(tmp_path / "gpu" / "best.pt")  # a policy the planner can load


def test_q4_learned_run_fits_a_51_byte_frame(tmp_path):
    """With --max-message-bytes 51 (one LoRa frame at its slowest data rate) a q4 learned team
    delivers every message it sends (f32 would lose them all to the cap). `sim` in this process."""
    import json

    from clirun import cli

    out = {}
    for fmt in ("q4", "f32"):
        path = tmp_path / f"{fmt}.json"
        r = cli("sim", "--planner", "learned", "--generate", "3", "--robots", "3", "--max-steps", "128",
                "--max-message-bytes", "51", "--message-format", fmt, "--summary-json", path)
        assert r.returncode == 0, r.stderr
        out[fmt] = json.loads(path.read_text())
    q4 = out["q4"]["messages"]
    assert q4["sent"] > 0 and q4["delivered"] == q4["sent"] and out["q4"]["success"]
    f32 = out["f32"]["messages"]
    assert f32["delivered"] == 3 * 2 and f32["dropped"]["size"] > 0  # only step 0's position-only messages fit


@pytest.mark.parametrize("fmt", ["f16", "q8", "q4"])
def test_quantisation_aware_training_hears_what_the_wire_carries(fmt):
    """fake_quantise equals the wire format's decode (comms.schema) and passes gradients through."""
    from agent.networks import fake_quantise
    from comms.schema import MESSAGE_FORMATS, dequantise, quantise

    torch.manual_seed(0)
    mu = (torch.randn(5, 64) * 3).requires_grad_(True)
    q = fake_quantise(mu, fmt)
    kind = MESSAGE_FORMATS[fmt]
    wire = np.stack([dequantise(quantise(v, kind), kind) for v in mu.detach().numpy()])
    assert np.allclose(q.detach().numpy(), wire, atol=1e-5 * 3)
    assert not torch.allclose(q, mu)  # the error is really there in the forward pass
    q.sum().backward()
    assert torch.equal(mu.grad, torch.ones_like(mu))  # straight through


def test_size_bucketed_batches_cover_each_team_step_once_with_little_padding():
    from agent.training.imitation import size_bucketed_batches

    rng = np.random.default_rng(0)
    sizes = rng.integers(10, 250, 2000)
    batches = size_bucketed_batches(sizes, 16, rng)
    flat = np.concatenate(batches)
    assert len(flat) == len(set(flat.tolist())) == 2000 // 16 * 16  # each at most once, whole batches
    assert all(len(b) == 16 for b in batches)
    pad = lambda bs: sum(sizes[b].max() * len(b) for b in bs) / sum(sizes[b].sum() for b in bs)  # noqa: E731
    random = [rng.permutation(2000)[k * 16:(k + 1) * 16] for k in range(125)]
    assert pad(batches) < 1.1 < 1.5 < pad(random)
    assert not np.array_equal(flat, np.sort(flat))  # and still shuffled


def test_imitation_resume_counts_only_finished_iterations(tmp_path):
    """A run stopped after collecting iteration 1 but before training on it resumes by collecting
    it again: its shard is not loaded too (checked to fail: loading every shard counted it twice)."""
    from agent.training.imitation import ImitationConfig, ImitationTrainer

    cfg = ImitationConfig(out=str(tmp_path / "run"), robots=3, max_steps=10, workers=0, net=SMALL.to_dict())
    t = ImitationTrainer(cfg)
    t.iteration = 1
    t._save()
    torch.save([{"k": 0}], tmp_path / "run" / "data" / "iter_000.pt")
    torch.save([{"k": 1}, {"k": 1}], tmp_path / "run" / "data" / "iter_001.pt")  # the cut-short iteration's
    again = ImitationTrainer(cfg)
    assert again.iteration == 1 and again.data == [{"k": 0}]


def test_hindsight_intents_are_where_the_sender_stands_k_steps_on():
    """--intent-ahead K: each robot's target is its own offset K decisions on. One decision on, it
    must be the robot's own node or a neighbour of it in that robot's observation (checked to fail
    with the team's positions indexed one robot off); K on, the sum of K single moves, held at the
    episode's end."""
    from agent.training.imitation import ImitationConfig, offsets_ahead, rollout

    torch.manual_seed(0)
    cfg = ImitationConfig(robots=3, max_steps=12, net=SMALL.to_dict(), intent_weight=1.0, intent_ahead=1)
    samples, _ = rollout(PolicyNet(SMALL), cfg, -3, 1, 0.5)
    assert samples and all(len(s["intent_ahead_1"]) == len(s["label"]) for s in samples)
    for s in samples:
        for f, nb, c, v in zip(s["feats"], s["neigh"], s["current"], s["intent_ahead_1"]):
            reach = [c] + [int(j) for j in nb[c] if j >= 0]
            assert np.abs(f[reach, :2] - v).max(-1).min() < 1e-4
    assert any(np.abs(v).max() > 0 for s in samples for v in s["intent_ahead_1"])
    where = [np.array([[0.0, 0.0], [5.0, 5.0]]), np.array([[4.0, 0.0], [5.0, 5.0]]), np.array([[4.0, 8.0], [5.0, 1.0]])]
    one, two = offsets_ahead(where, 1), offsets_ahead(where, 2)
    assert len(one) == len(two) == 2
    assert np.allclose(two[0], one[0] + one[1]) and np.allclose(two[1], one[1])  # held at the end


def test_the_intent_loss_reads_its_own_target_and_skips_steps_without_it():
    """The intent MSE is each sender's own message against its own hindsight target, over the team
    steps that hold one (an older shard's have none: checked to fail reading the expert's target)."""
    import torch.nn.functional as F

    from agent.training.imitation import ImitationConfig, batch_loss, rollout

    torch.manual_seed(0)
    net = PolicyNet(NetConfig(layers=2, intent_head=True))
    cfg = ImitationConfig(robots=3, max_steps=8, net=net.config.to_dict(), intent_weight=1.0, intent_ahead=3)
    samples, _ = rollout(None, cfg, -3, 1, 1.0)
    teams = samples[:4]
    for t in teams[2:]:
        t.pop("intent_ahead_3")  # as if from an older shard
    stats: dict = {}
    batch_loss(net, teams, False, 0.0, np.random.default_rng(0), 1.0, stats=stats, intent_entry="intent_ahead_3")
    with torch.no_grad():
        mu = net.encode(collate([(f, nb, c) for t in teams[:2] for f, nb, c in zip(t["feats"], t["neigh"], t["current"])]))[1]
        target = torch.from_numpy(np.stack([v for t in teams[:2] for v in t["intent_ahead_3"]]))
        ref = F.mse_loss(net.intent(mu), target).item()
    assert abs(stats["intent_mse"] - ref) < 1e-4


def test_a_resumed_run_keeps_the_settings_that_define_it(tmp_path):
    """Resumed with another loss weight, team size or network it stops with one line naming what
    differs (a run would otherwise mix two trainings under one name); the schedule may change."""
    from agent.planners import CheckpointError
    from agent.training.imitation import ImitationConfig, ImitationTrainer

    cfg = ImitationConfig(out=str(tmp_path / "run"), robots=3, max_steps=10, workers=0, net=SMALL.to_dict(),
                          intent_weight=0.5)
    ImitationTrainer(cfg)._save()
    ImitationTrainer(replace(cfg, lr=1e-4, iterations=9, batches_per_iter=3))  # the schedule: resumes
    for changed, name in ((dict(intent_weight=0.0), "intent_weight"), (dict(robots_max=8), "robots_max"),
                          (dict(link_drop=0.0), "link_drop"), (dict(maps=str(tmp_path)), "maps"),
                          (dict(net={**SMALL.to_dict(), "message_positions": True}), "net.message_positions")):
        with pytest.raises(CheckpointError, match=f"trained with {name} "):
            ImitationTrainer(replace(cfg, **changed))
    # a checkpoint from before a network setting existed holds that setting at its default
    ck = tmp_path / "run" / "ckpt.pt"
    blob = torch.load(ck, weights_only=False)
    blob["config"]["net"] = {k: v for k, v in blob["config"]["net"].items() if k != "message_positions"}
    torch.save(blob, ck)
    ImitationTrainer(cfg)


def test_a_resumed_run_takes_the_new_learning_rate_and_compares_map_folders_resolved(tmp_path, monkeypatch):
    """The schedule may change on resume, and does: the optimiser's restored state would bring back
    the saved learning rate (checked to fail without resetting it). A map folder is one folder
    however it is spelled from wherever the run is resumed; another folder of the same name is not."""
    from agent.planners import CheckpointError
    from agent.training.imitation import ImitationConfig, ImitationTrainer
    from agent.training.sac import SACConfig, SACLearner

    (tmp_path / "a" / "maps").mkdir(parents=True)
    (tmp_path / "maps").mkdir()
    monkeypatch.chdir(tmp_path / "a")
    cfg = ImitationConfig(out=str(tmp_path / "run"), maps="maps", robots=3, max_steps=10, workers=0,
                          net=SMALL.to_dict(), lr=3e-4)
    ImitationTrainer(cfg)._save()
    monkeypatch.chdir(tmp_path)
    assert ImitationTrainer(replace(cfg, maps="a/maps", lr=1e-4)).opt.param_groups[0]["lr"] == 1e-4
    with pytest.raises(CheckpointError, match="trained with maps "):
        ImitationTrainer(replace(cfg, maps="maps"))
    sac = SACConfig(robots=2, max_steps=5, lr=1e-5, net=SMALL.to_dict(), workers=0)
    resumed = SACLearner(replace(sac, lr=1e-4, critic_lr=3e-4))
    resumed.load(SACLearner(sac).state())
    assert [o.param_groups[0]["lr"] for o in (resumed.opt_actor, resumed.opt_q, resumed.opt_alpha)] == [1e-4, 3e-4, 1e-3]


def test_a_run_keeps_its_teacher_and_labels_with_it(tmp_path):
    """--teacher: the run copies the teacher in and rolls out with the copy; resumed with another
    file in its place it stops with a one-line error (a run's labels come from one teacher)."""
    from agent.planners import CheckpointError
    from agent.training.imitation import ImitationConfig, ImitationTrainer

    torch.manual_seed(0)
    teacher = tmp_path / "teacher.pt"
    torch.save({"policy": PolicyNet(SMALL).state_dict(), "net_config": SMALL.to_dict()}, teacher)
    cfg = ImitationConfig(out=str(tmp_path / "run"), robots=2, max_steps=4, workers=0, net=SMALL.to_dict(),
                          teacher=str(teacher))
    t = ImitationTrainer(cfg)
    pinned = str((tmp_path / "run" / "teacher.pt").resolve())
    assert t.cfg.teacher == pinned and t.pool.workers[0].cfg.teacher == pinned
    assert (tmp_path / "run" / "teacher.pt").read_bytes() == teacher.read_bytes()
    samples, _ = t.pool.workers[0].collect([(-3, 1, 1.0, True, 2)], use_student=False)[0]
    assert samples and all(0 <= y < (nb[c] >= 0).sum() for s in samples for nb, c, y in zip(s["neigh"], s["current"], s["label"]))
    ImitationTrainer(cfg)  # the same file again: resumes
    torch.save({"policy": PolicyNet(SMALL).state_dict(), "net_config": SMALL.to_dict()}, teacher)  # other weights
    with pytest.raises(CheckpointError, match="not the teacher"):
        ImitationTrainer(cfg)
    with pytest.raises(CheckpointError, match="labelled by the teacher"):  # resumed without it
        ImitationTrainer(replace(cfg, teacher=None))
    mtsp = ImitationConfig(out=str(tmp_path / "mtsp"), robots=2, max_steps=4, workers=0, net=SMALL.to_dict())
    ImitationTrainer(mtsp)._save()
    with pytest.raises(CheckpointError, match="labelled by the mTSP expert"):  # a teacher for an mTSP run
        ImitationTrainer(replace(mtsp, teacher=str(teacher)))
    with pytest.raises(ValueError, match="needs a teacher"):  # soft labels need a teacher's distribution
        ImitationTrainer(replace(mtsp, out=str(tmp_path / "soft"), soft_weight=1.0))
    (tmp_path / "mtsp" / "data" / "iter_000.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="another expert"):  # nor its shards as prior data
        ImitationTrainer(replace(cfg, out=str(tmp_path / "run2"), teacher=str(tmp_path / "run" / "teacher.pt"),
                                 prior_data=(str(tmp_path / "mtsp"),)))


def _four_node_observation(step: int):
    """Compact nodes 0..3 = lattice 10..13: B (1) and C (2) 8 m from the robot at A (0), D (3)
    behind C the only node with utility."""
    from agent.graph import Observation

    xy = np.array([[0.0, 0.0], [-8.0, 0.0], [8.0, 0.0], [16.0, 0.0]])
    neigh = np.array([[0, 1, 2], [1, 0, -1], [2, 0, 3], [3, 2, -1]])
    return Observation(0, step, np.array([10, 11, 12, 13]), xy, np.zeros((4, 5), np.float32), neigh, 0,
                       np.array([0, 0, 0, 5]), np.array([0.0, 8.0, 8.0, 16.0]), np.array([-9999, 0, 0, 2]))


def test_a_two_node_cycle_is_broken_towards_the_nearest_utility():
    """A, B, A, then B again: the second swing goes one step towards the nearest node with utility
    instead; a swing that is not the second (steps not consecutive) is left alone."""
    # compact nodes 0..3 = lattice 10..13; from A (0): B (1) and C (2) 8 m away, D (3) behind C has utility
    obs = _four_node_observation(step=2)
    p = LearnedPlanner.__new__(LearnedPlanner)
    p.cycles_broken = 0
    hist = [(0, 10, 0), (1, 11, 0)]  # (step, lattice node, known cells) of its last decisions
    assert p._break_cycle(obs, hist, 10, 11) == 12 and p.cycles_broken == 1
    obs.step = 3  # the robot did not decide at step 2 (someone else chose): no cycle of its own
    assert p._break_cycle(obs, hist, 10, 11) == 11
    obs.step, obs.utility = 2, np.zeros(4, int)
    assert p._break_cycle(obs, hist, 10, 11) == 11  # nothing left to explore: the policy's choice stands


@pytest.mark.parametrize("ema", [0.0, 0.9])
def test_imitation_aggregates_prior_runs_and_acts_with_the_average(tmp_path, ema):
    """--prior-data: an earlier run's shards join the data; --ema: the weights rolled out and saved
    are the running average (checked to fail with policy_state returning the trained weights)."""
    from agent.training.imitation import ImitationConfig, ImitationTrainer

    (tmp_path / "old" / "data").mkdir(parents=True)
    torch.save([{"k": 0}, {"k": 1}], tmp_path / "old" / "data" / "iter_000.pt")
    cfg = ImitationConfig(out=str(tmp_path / "run"), robots=3, max_steps=10, workers=0, net=SMALL.to_dict(),
                          prior_data=(str(tmp_path / "old"),), ema=ema)
    t = ImitationTrainer(cfg)
    assert t.data == [{"k": 0}, {"k": 1}] and t.prior == 2
    before = {k: v.clone() for k, v in t.net.state_dict().items()}
    with torch.no_grad():
        for v in t.net.parameters():
            v.add_(1.0)
    t._update_ema()
    k = next(iter(dict(t.net.named_parameters())))
    acted = t.policy_state()[k]
    expect = before[k] + (1 - ema) if ema else before[k] + 1
    assert torch.allclose(acted, expect, atol=1e-6)
    t._save()
    assert torch.allclose(ImitationTrainer(cfg).policy_state()[k], expect, atol=1e-6)  # resumes the average too
    with pytest.raises(FileNotFoundError):
        ImitationTrainer(ImitationConfig(out=str(tmp_path / "run2"), workers=0, net=SMALL.to_dict(),
                                         prior_data=(str(tmp_path / "none"),)))


def test_coverage_target_and_head_reach_the_senders():
    """Rollouts record, per robot node, whether utility remains for the team (union map, stood-on
    nodes excluded): team mates cover part of what a robot still sees. The coverage loss trains
    the head and, through the messages, the senders' message layer; with every link lost it
    cannot reach them (checked to fail with the loss's gradient cut at the messages)."""
    from agent.training.imitation import ImitationConfig, coverage_loss, rollout, team_logp

    cfg = ImitationConfig(robots=3, max_steps=12, net=SMALL.to_dict())
    samples, _ = rollout(None, cfg, 3, 1, 1.0)
    own = np.concatenate([f[:, 2] > 0 for s in samples for f in s["feats"]])
    team = np.concatenate([tu for s in samples for tu in s["team_util"]])
    assert own.shape == team.shape and own.sum() > 0
    assert team[own].mean() < 0.9  # some of what a robot still sees, its team mates have covered
    torch.manual_seed(0)
    net = PolicyNet(NetConfig(layers=2, coverage_head=True))
    part = [s for s in samples if any(m is not None for m in s["msg"])][:6]
    def grad(keep, detach):  # the coverage loss's gradient on the message layer
        net.zero_grad()
        _, _, _, h, f_co = team_logp(net, part, detach, keep, np.random.default_rng(0), with_context=True)
        coverage_loss(net, part, h, f_co).backward()
        return net.msg_proj.weight.grad.clone()

    # the part of it that comes through the senders' vectors: present when links carry them,
    # none when every link is lost
    assert not torch.allclose(grad(None, False), grad(None, True))
    assert torch.allclose(grad(0.0, False), grad(0.0, True))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    losses = []
    for _ in range(15):
        _, _, _, h, f_co = team_logp(net, part, False, None, None, with_context=True)
        loss = coverage_loss(net, part, h, f_co)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0]
    old = [{k: v for k, v in s.items() if k != "team_util"} for s in part]  # data from before the target
    _, _, _, h, f_co = team_logp(net, old, False, None, None, with_context=True)
    assert coverage_loss(net, old, h, f_co) is None


def test_a_longer_loop_without_new_cells_is_left_for_the_nearest_utility():
    """Six decisions without a new cell and a return to a node stood on: the robot follows the
    path to the nearest utility (one step a decision) until something new is sensed; a return
    while cells are still being gained is left alone (checked to fail with the known-cells test
    removed from the stall condition)."""
    from types import SimpleNamespace

    # compact nodes 0..3 = lattice 10..13; the robot at 0, nearest utility at 3 via 2
    obs = _four_node_observation(step=6)
    view = SimpleNamespace(belief=np.zeros((4, 4), np.int8))  # every cell known: 16, unchanging
    def planner(history):  # the loop rule alone (the two-node rule would take this A, B swing first)
        p = LearnedPlanner.__new__(LearnedPlanner)
        p._recovery, p.recoveries, p._history = None, 0, history
        p._break_cycle = lambda obs, hist, here, target: target
        return p

    p = planner([(k, 11 if k % 2 else 10, 16) for k in range(6)])  # A, B, A, B ... without a new cell
    assert p._leave_loops(obs, view, 11) == 12 and p.recoveries == 1
    obs.step, obs.current, obs.dist_m, obs.pred = 7, 2, np.array([8.0, 11.3, 0.0, 8.0]), np.array([2, 0, -9999, 2])
    assert p._leave_loops(obs, view, 10) == 13  # the recovery goes on to its goal
    view.belief[0, 0] = -1  # ... until something new: the cell count changed, the policy decides
    obs.step = 8
    assert p._leave_loops(obs, view, 10) == 10 and p._recovery is None
    q = planner([(k, 11 if k % 2 else 10, 10 + k) for k in range(6)])  # cells gained every step
    obs.step, obs.current, obs.dist_m, obs.pred = 6, 0, np.array([0.0, 8.0, 8.0, 16.0]), np.array([-9999, 0, 0, 2])
    assert q._leave_loops(obs, view, 11) == 11 and q.recoveries == 0


def test_team_positions_read_back_from_the_features(dungeon):
    """Old training data recorded no positions: they are read back from the occupancy features, and
    must be the robots' true ones (and refuse observations that are not one team at one step)."""
    from agent.graph import POS_SCALE_M, team_positions

    from agent.planners.greedy import GreedyPlanner

    steps = []  # each step's observations, as rollout stores them (built after receiving)
    ep = Episode(dungeon, lambda i: GreedyPlanner(), EpisodeConfig(n_robots=4, seed=2, world=WorldConfig(max_steps=12)))
    ep.run(choose=lambda ep, obs, latest: steps.append([obs[i] for i in sorted(obs)]) or {})
    assert len(steps) > 6
    for obs in steps:
        truth = np.stack([(o.xy[o.current] - obs[0].xy[obs[0].current]) / POS_SCALE_M for o in obs])
        got = team_positions([o.features for o in obs])
        assert got is not None and np.allclose(got, truth, atol=0.05 / POS_SCALE_M)
    moved = [o for o in steps[-1]]
    moved[1] = steps[0][1]  # robot 1 from another step: its view of the team does not fit
    assert not np.allclose(steps[0][1].xy[steps[0][1].current], steps[-1][1].xy[steps[-1][1].current])
    assert team_positions([o.features for o in moved]) is None


@pytest.mark.parametrize("reader", [False, True])
def test_training_hears_each_message_from_where_deployment_does(dungeon, reader):
    """With message positions, a receiver's decision reads each sender's offset. Deployment takes it
    from the message header, training from the stored features: the log-probabilities every robot
    computed in an episode are the ones team_logp recomputes from the stored team steps. With a
    slot reader, each slot's offset too (deployment: ``slot_offsets``; training: the batch's features)."""
    from agent.planners.learned import _numpy_of
    from agent.training.imitation import team_logp

    torch.manual_seed(0)
    net = PolicyNet(NetConfig(layers=2, message_positions=True, slot_reader=reader)).eval()
    with torch.no_grad():  # they start at zero (a fine-tune decides as before): make them matter
        net.msg_pos[2].weight.normal_(0, 1.0)
        if reader:
            net.reader.out[2].weight.normal_(0, 1.0)
    pol = _numpy_of(net)
    deployed: list[np.ndarray] = []
    decide = pol.decide
    pol.decide = lambda *a: deployed.append(decide(*a)) or deployed[-1]
    ep = Episode(dungeon, lambda i: LearnedPlanner(pol), EpisodeConfig(n_robots=3, seed=0, world=WorldConfig(max_steps=8)))
    teams, prev = [], {}

    def choose(ep, obs, latest):  # what rollout stores
        alive = sorted(obs)
        teams.append({"feats": [obs[i].features for i in alive], "neigh": [obs[i].neighbours for i in alive],
                      "current": [obs[i].current for i in alive], "label": [0] * len(alive),
                      "msg": [prev.get(i) for i in alive]})
        prev.update({i: (obs[i].features, obs[i].neighbours, obs[i].current) for i in alive})
        return {}

    ep.run(choose=choose)
    with torch.no_grad():
        logp, _ = team_logp(net, teams, False, None, None)
    assert len(deployed) == len(logp) > 6
    ours = np.stack(deployed)
    fin = np.isfinite(ours)
    assert np.array_equal(fin, np.isfinite(logp.numpy()))
    assert np.allclose(ours[fin], logp.numpy()[fin], atol=1e-4)
    if reader:
        return
    with torch.no_grad():  # and the offsets matter: heard from nowhere, the decisions differ
        net.msg_pos[2].bias.fill_(0.0)
        far = team_logp(net, [{**t, "feats": [f * np.array([3, 3, 1, 1, 1], np.float32) for f in t["feats"]]}
                              for t in teams], False, None, None)[0]
    assert not np.allclose(far.numpy()[fin], logp.numpy()[fin], atol=1e-3)


@pytest.mark.parametrize("added", ["message_positions", "slot_reader"])
def test_a_policy_given_a_message_reader_starts_deciding_as_before(observations, added):
    """A part added to a policy to fine-tune it (message positions, the slot reader) starts at
    zero: the decisions are the old policy's until training moves it, and then they move."""
    torch.manual_seed(0)
    base = {**SMALL.to_dict(), "message_positions": added == "slot_reader"}
    old = PolicyNet(NetConfig(**base)).eval()
    if old.msg_pos is not None:
        with torch.no_grad():
            old.msg_pos[2].weight.normal_(0, 1.0)
    new = PolicyNet(NetConfig(**{**base, added: True})).eval()
    missing, unexpected = new.load_state_dict(old.state_dict(), strict=False)
    prefix = {"message_positions": "msg_pos.", "slot_reader": "reader."}[added]
    assert not unexpected and missing and all(k.startswith(prefix) for k in missing)
    g = collate([obs_item(o) for o in observations[:3]])
    with torch.no_grad():
        h, mu = old.encode(g)
        rec, mask, rel = team_messages(mu, torch.zeros(3, dtype=torch.long), pos=torch.randn(3, 2))
        before = old.decide(g, h, mu, rec, mask, rel if old.msg_pos is not None else None)
        assert torch.allclose(before, new.decide(g, h, mu, rec, mask, rel))
        (new.msg_pos[2] if added == "message_positions" else new.reader.out[2]).weight.normal_(0, 1.0)
        assert not torch.allclose(before, new.decide(g, h, mu, rec, mask, rel), atol=1e-3)
    with pytest.raises(ValueError):  # never built or run without positions: it reads them
        if added == "message_positions":
            new.decide(g, h, mu, rec, mask)
        else:
            PolicyNet(NetConfig(**{**SMALL.to_dict(), "slot_reader": True}))


def test_train_refuses_an_init_its_network_cannot_hold(tmp_path):
    """Checked before any data loads, with a one-line error: a policy that reads message positions
    fine-tuned without --message-positions (or with other --layers). In this process (the CLI the
    settings build): exit 2 is the one-line user error; an escaping exception would exit 1."""
    from clirun import cli

    ck = tmp_path / "p.pt"
    cfg = NetConfig(layers=1, message_positions=True)
    torch.save({"policy": PolicyNet(cfg).state_dict(), "net_config": cfg.to_dict()}, ck)
    rd = tmp_path / "r.pt"
    cfg_r = NetConfig(layers=1, message_positions=True, slot_reader=True)
    torch.save({"policy": PolicyNet(cfg_r).state_dict(), "net_config": cfg_r.to_dict()}, rd)
    for init, extra, says in ((ck, [], "--message-positions"), (ck, ["--message-positions"], "--layers 1"),
                              (rd, ["--message-positions"], "--slot-reader"), (None, ["--slot-reader"], "--message-positions")):
        layers = [] if says == "--layers 1" else ["--layers", "1"]
        given = ["--init", str(init)] if init else []
        r = cli("train", *given, "--out", tmp_path / "o", "--workers", "0", *layers, *extra)
        assert r.returncode == 2 and says in r.stderr, r.stderr[-800:]
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
        assert not (tmp_path / "o" / "data").exists()
