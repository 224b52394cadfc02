"""The NumPy forward pass every planner runs equals the torch PolicyNet that training updates."""

import os

import numpy as np
import pytest
import torch

from agent.inference import NumpyPolicy, export_npz, load_weights, sidecar_path
from agent.networks import NetConfig, PolicyNet, collate, obs_item
from agent.planners import DEFAULT_CHECKPOINT
from agent.planners.learned import LearnedPlanner, _numpy_of, action_slots, load_policy, slot_offsets
from tests.conftest import greedy_team_steps


@pytest.fixture(scope="module")
def team_steps(dungeon):
    """Observations of 4-robot team steps (graphs of different sizes)."""
    return greedy_team_steps(dungeon, 4, 3, 8, max_steps=12)


def _torch_team(net, obs, received, rel=None):
    with torch.no_grad():
        g = collate([obs_item(o) for o in obs])
        h, mu = net.encode(g)
        rec = torch.from_numpy(received).expand(len(obs), -1, -1)
        rel_t = None if rel is None else torch.from_numpy(rel)[None].expand(len(obs), -1, -1)
        logp = net.decide(g, h, mu, rec, torch.ones(rec.shape[:2], dtype=torch.bool), rel_t)
    return h.numpy(), mu.numpy(), logp.numpy()


@pytest.mark.parametrize("seed,positions,reader", [(0, False, False), (1, False, False), (2, True, False), (3, True, True)])
def test_numpy_policy_equals_torch(team_steps, seed, positions, reader):
    torch.manual_seed(seed)
    net = PolicyNet(NetConfig(message_positions=positions, slot_reader=reader)).eval()  # random weights
    rng = np.random.default_rng(seed)
    rel = None
    if positions:  # its position embedding (and the slot reader's output) start at zero: made to matter, or the test could not fail
        with torch.no_grad():
            for layer in (net.msg_pos[2], *((net.reader.out[2],) if reader else ())):
                layer.weight.normal_(0, 0.5)
                layer.bias.normal_(0, 0.5)
        rel = rng.normal(size=(3, 2)).astype(np.float32)
    pol = _numpy_of(net)
    received = rng.normal(size=(3, 64)).astype(np.float32)
    for obs in team_steps:
        h, mu, logp = _torch_team(net, obs, received, rel)
        packed = pol.encode([obs_item(o) for o in obs])
        for j, (o, (hn, mun)) in enumerate(zip(obs, packed)):
            n = len(o.features)
            assert np.allclose(hn, h[j, :n], atol=1e-4) and np.allclose(mun, mu[j], atol=1e-4)
            alone_h, alone_mu = pol.encode([obs_item(o)])[0]  # packing does not change a robot's result
            assert np.allclose(alone_h, hn, atol=1e-5) and np.allclose(alone_mu, mun, atol=1e-5)
            lp = pol.decide(hn, mun, action_slots(o), received, rel, slot_offsets(o.features, action_slots(o)))
            fin = np.isfinite(logp[j])
            assert np.array_equal(np.isfinite(lp), fin)  # masked slots stay masked
            assert np.allclose(lp[fin], logp[j][fin], atol=1e-4)
            assert lp.argmax() == logp[j].argmax()
        none = np.zeros((0, 64), np.float32)  # no messages heard: only the learned null key
        alone = pol.decide(packed[0][0], packed[0][1], action_slots(obs[0]), none, None if rel is None else rel[:0],
                           slot_offsets(obs[0].features, action_slots(obs[0])))
        ref = _torch_team(net, obs[:1], none, None if rel is None else rel[:0])[2][0]
        assert np.allclose(alone[np.isfinite(ref)], ref[np.isfinite(ref)], atol=1e-4)
    if positions:  # the offsets change the decision: where a message comes from is read
        moved = pol.decide(hn, mun, action_slots(o), received, rel + 1.0, slot_offsets(o.features, action_slots(o)))
        assert not np.allclose(moved[fin], lp[fin], atol=1e-3)
    if reader:
        sl = action_slots(o)
        offsets = slot_offsets(o.features, sl)
        sd = {k: v.detach().numpy() for k, v in net.state_dict().items() if not k.startswith("reader.")}
        without = NumpyPolicy(sd, {**net.config.to_dict(), "slot_reader": False}).decide(hn, mun, sl, received, rel)
        assert not np.allclose(without[fin], lp[fin], atol=1e-3)  # it adds to the decision
        ok = sl >= 0
        coop = pol.coop_in(received)
        heard = pol.reader(hn[sl[ok]], offsets[ok], coop, rel)
        assert not np.allclose(heard, pol.reader(hn[sl[ok]], offsets[ok], pol.coop_in(np.zeros_like(received)), rel), atol=1e-3)
        assert not np.allclose(heard, pol.reader(hn[sl[ok]], offsets[ok], coop, rel + 1.0), atol=1e-3)  # what and from where
        with pytest.raises(ValueError):  # never run without the slots' offsets: it reads them
            pol.decide(hn, mun, sl, received, rel)


def test_weights_follow_training_updates():
    torch.manual_seed(0)
    net = PolicyNet(NetConfig(layers=1))
    a = _numpy_of(net)
    assert _numpy_of(net) is a  # unchanged weights: converted once
    opt = torch.optim.SGD(net.parameters(), 0.1)
    net.msg_proj.bias.sum().backward()
    opt.step()
    b = _numpy_of(net)
    assert b is not a and np.allclose(b.msg_proj.b, net.msg_proj.bias.detach().numpy())


def test_sidecar_must_match_its_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    torch.manual_seed(0)
    net = PolicyNet(NetConfig(layers=1))
    path = tmp_path / "p.pt"
    torch.save({"policy": net.state_dict(), "net_config": net.config.to_dict()}, path)
    export_npz(path)
    sd, _ = load_weights(path)
    assert np.array_equal(sd["msg_proj.bias"], net.msg_proj.bias.detach().numpy())
    with torch.no_grad():  # the checkpoint changes; its old sidecar must not be used
        net.msg_proj.bias += 1.0
    torch.save({"policy": net.state_dict(), "net_config": net.config.to_dict()}, path)
    sd, _ = load_weights(path)
    assert np.array_equal(sd["msg_proj.bias"], net.msg_proj.bias.detach().numpy())


def test_a_checkpoint_rewritten_on_disk_is_loaded_again(tmp_path, monkeypatch):
    """Planners share one loaded policy per checkpoint file (however the path is spelled), and a
    file rewritten in place of it (as training rewrites best.pt and --ship-to) gives the new
    weights, not the ones first read (checked to fail with the old cache keyed by the path)."""
    from agent.checkpoint import save_policy
    from agent.planners.learned import shared_policy

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    torch.manual_seed(0)
    net = PolicyNet(NetConfig(layers=1))
    path = tmp_path / "p.pt"
    save_policy(path, net.state_dict(), net.config.to_dict(), {})
    first = shared_policy(path)
    monkeypatch.chdir(tmp_path)
    assert shared_policy("p.pt") is first and LearnedPlanner(checkpoint=path).net is first
    with torch.no_grad():
        net.msg_proj.bias += 1.0
    save_policy(path, net.state_dict(), net.config.to_dict(), {})
    again = shared_policy(path)
    assert again is not first and np.array_equal(again.msg_proj.b, net.msg_proj.bias.detach().numpy())
    assert not np.array_equal(first.msg_proj.b, again.msg_proj.b)
    assert shared_policy(path) is again and LearnedPlanner(checkpoint=path).net is again


def test_loading_a_policy_leaves_the_process_blas_threads_alone():
    """The BLAS thread count is a process-wide setting: loading a policy (as any importer of the
    planners may) keeps it; the entry points' limit_blas_threads sets one thread in every BLAS
    library, those loaded after it too (SciPy's). In a fresh process (this one's entry already set
    it). Checked to fail with the limit back inside NumpyPolicy.load (on a machine with 2 CPUs)."""
    import subprocess
    import sys

    code = ("import threadpoolctl, numpy;"
            "n = lambda: {i['filepath']: i['num_threads'] for i in threadpoolctl.threadpool_info() if i['user_api'] == 'blas'};"
            "before = n(); from agent.planners.learned import load_policy; load_policy(); after = n();"
            "from agent.inference import limit_blas_threads; limit_blas_threads(); import scipy.linalg;"
            "print(all(after[k] == v for k, v in before.items()), set(n().values()) == {1})")
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["True", "True"]


def test_shipped_sidecar_matches_and_deploys_without_torch(dungeon):
    """The shipped checkpoint's sidecar is current (re-export after shipping a new policy), and a
    learned episode in a fresh process never imports torch."""
    import subprocess
    import sys

    assert sidecar_path(DEFAULT_CHECKPOINT).exists()
    sd, cfg = load_weights(DEFAULT_CHECKPOINT)
    from agent.inference import _read_npz, file_sha256

    assert _read_npz(sidecar_path(DEFAULT_CHECKPOINT), file_sha256(DEFAULT_CHECKPOINT)) is not None, \
        "agent/checkpoints/learned.npz is stale: python -c 'from agent.inference import export_npz; ...'"
    code = ("import sys; from world.maps import generate_dungeon; from agent.episode import Episode, EpisodeConfig;"
            "from agent.planners import make_planner; from world.world import WorldConfig;"
            "Episode(generate_dungeon(1), lambda i: make_planner('learned'), EpisodeConfig(n_robots=2, seed=0,"
            " world=WorldConfig(max_steps=3))).run(); print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"
    assert isinstance(load_policy(), NumpyPolicy)
    p = LearnedPlanner()
    assert isinstance(p.net, NumpyPolicy)
