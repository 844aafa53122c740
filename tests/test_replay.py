"""Replay buffer: vectorised adds, ring overwrite, uniform sampling, relabelling, persistence."""

import numpy as np
import pytest
import torch

from agents.replay import Batch, ReplayBuffer

OBS, ACT, TERMS = 3, 2, 4


def transitions(ids: np.ndarray, terminated: bool = False) -> tuple[np.ndarray, ...]:
    """Transitions whose every field encodes its id, so a sampled row can be checked whole."""
    ids = np.asarray(ids, dtype=np.float64)
    n = len(ids)
    obs = np.repeat(ids[:, None], OBS, axis=1)
    action = -np.repeat(ids[:, None], ACT, axis=1)
    reward = 2 * ids
    terms = ids[:, None] * np.arange(1, TERMS + 1)
    next_obs = obs + 0.5
    done = np.full(n, float(terminated))
    return obs, action, reward, terms, next_obs, done


def make(capacity: int = 10) -> ReplayBuffer:
    return ReplayBuffer(capacity, OBS, ACT, TERMS)


def stored_ids(buf: ReplayBuffer) -> list[int]:
    return buf.stored().obs[:, 0].int().tolist()


def test_add_stores_every_field_in_slot_order():
    buf = make(10)
    buf.add_batch(*transitions(np.arange(4), terminated=True))
    assert len(buf) == 4 and buf.ptr == 4
    s = buf.stored()
    assert s.obs.dtype == torch.float32 and s.obs.shape == (4, OBS)
    assert s.action.shape == (4, ACT) and s.terms.shape == (4, TERMS)
    assert s.reward.shape == (4,) and s.terminated.shape == (4,)
    np.testing.assert_array_equal(s.reward.numpy(), [0, 2, 4, 6])
    np.testing.assert_array_equal(s.next_obs[:, 0].numpy(), [0.5, 1.5, 2.5, 3.5])
    np.testing.assert_array_equal(s.terms[3].numpy(), [3, 6, 9, 12])
    assert s.terminated.tolist() == [1.0] * 4


def test_ring_overwrites_oldest_first():
    buf = make(5)
    buf.add_batch(*transitions(np.arange(3)))
    buf.add_batch(*transitions(np.arange(3, 7)))
    assert len(buf) == 5 and buf.ptr == 2
    assert stored_ids(buf) == [5, 6, 2, 3, 4]


def test_batch_larger_than_capacity_matches_sequential_adds():
    one_by_one, at_once = make(5), make(5)
    one_by_one.add_batch(*transitions([100]))
    at_once.add_batch(*transitions([100]))
    for i in range(12):
        one_by_one.add_batch(*transitions([i]))
    at_once.add_batch(*transitions(np.arange(12)))
    assert stored_ids(at_once) == stored_ids(one_by_one) == [9, 10, 11, 7, 8]
    assert at_once.ptr == one_by_one.ptr == 3


def test_sample_draws_whole_transitions_from_filled_part_only():
    buf = make(100)
    buf.add_batch(*transitions(np.arange(3)))
    b = buf.sample(1000, torch.Generator().manual_seed(0))
    assert isinstance(b, Batch) and b.obs.shape == (1000, OBS) and b.reward.shape == (1000,)
    ids = b.obs[:, 0]
    assert set(ids.int().tolist()) == {0, 1, 2}  # uniform over 3: all appear, nothing unfilled
    # Every field of a sampled row belongs to the same transition.
    torch.testing.assert_close(b.action, -ids[:, None].expand(-1, ACT))
    torch.testing.assert_close(b.reward, 2 * ids)
    torch.testing.assert_close(b.next_obs, b.obs + 0.5)


def test_sample_is_reproducible_with_a_seeded_generator():
    buf = make(100)
    buf.add_batch(*transitions(np.arange(100)))
    a = buf.sample(64, torch.Generator().manual_seed(7))
    b = buf.sample(64, torch.Generator().manual_seed(7))
    c = buf.sample(64, torch.Generator().manual_seed(8))
    assert torch.equal(a.obs, b.obs) and not torch.equal(a.obs, c.obs)


def test_sample_empty_raises():
    with pytest.raises(ValueError, match="empty"):
        make().sample(4)


@pytest.mark.parametrize("field", range(6))
def test_add_rejects_wrong_shapes(field):
    arrays = list(transitions(np.arange(4)))
    arrays[field] = arrays[field][:, None] if arrays[field].ndim == 1 else arrays[field][:, :1]
    with pytest.raises(ValueError, match="expected shape"):
        make().add_batch(*arrays)


def test_add_rejects_non_finite():
    arrays = list(transitions(np.arange(4)))
    arrays[2][1] = np.nan
    buf = make()
    with pytest.raises(ValueError, match="non-finite"):
        buf.add_batch(*arrays)
    assert len(buf) == 0


def test_relabel_recomputes_every_stored_reward_exactly():
    rng = np.random.default_rng(0)
    buf = make(8)
    n = 11  # wraps: all 8 slots filled
    terms = rng.normal(size=(n, TERMS)) * 100
    obs = rng.normal(size=(n, OBS))
    buf.add_batch(obs, rng.normal(size=(n, ACT)), terms.sum(1), terms, obs, np.zeros(n))
    weights = np.array([1.0, 0.0, 0.5, -2.0])
    before = buf.stored().reward.clone()
    buf.relabel(weights)
    stored_terms = buf.stored().terms.double().numpy()
    expected = (stored_terms @ weights).astype(np.float32)
    np.testing.assert_allclose(buf.stored().reward.numpy(), expected, rtol=1e-6, atol=1e-4)
    assert not torch.allclose(before, buf.stored().reward)
    with pytest.raises(ValueError, match="weights"):
        buf.relabel(np.ones(TERMS + 1))


def test_relabel_leaves_unfilled_slots_alone():
    buf = make(10)
    buf.add_batch(*transitions(np.arange(1, 4)))
    buf.relabel(np.ones(TERMS))
    np.testing.assert_array_equal(buf.stored().reward.numpy(), [10, 20, 30])  # ids * (1+2+3+4)
    buf.add_batch(*transitions([7]))  # a later add keeps its own reward
    assert buf.stored().reward[3].item() == 14


def test_save_load_round_trip(tmp_path):
    buf = make(6)
    buf.add_batch(*transitions(np.arange(9)))  # wrapped: ptr = 3
    path = tmp_path / "replay.pt"
    buf.save(path)
    restored = make(6)
    restored.load(path)
    assert (restored.ptr, restored.size) == (buf.ptr, buf.size) == (3, 6)
    for a, b in zip(restored.stored(), buf.stored(), strict=True):
        assert (a is None and b is None) or torch.equal(a, b)  # discount: None
    # The write pointer was restored: the next add overwrites the same (oldest) slot.
    buf.add_batch(*transitions([50]))
    restored.add_batch(*transitions([50]))
    assert stored_ids(restored) == stored_ids(buf) == [6, 7, 8, 50, 4, 5]


def test_state_dict_keeps_only_the_filled_part():
    buf = make(1000)
    buf.add_batch(*transitions(np.arange(5)))
    state = buf.state_dict()
    assert state["obs"].shape == (5, OBS) and state["size"] == 5 and state["capacity"] == 1000


@pytest.mark.parametrize(
    "other",
    [
        dict(capacity=7, obs_dim=OBS, act_dim=ACT, num_terms=TERMS),
        dict(capacity=6, obs_dim=OBS + 1, act_dim=ACT, num_terms=TERMS),
        dict(capacity=6, obs_dim=OBS, act_dim=ACT - 1, num_terms=TERMS),
        dict(capacity=6, obs_dim=OBS, act_dim=ACT, num_terms=TERMS + 3),
    ],
)
def test_load_into_wrong_shape_errors(tmp_path, other):
    buf = make(6)
    buf.add_batch(*transitions(np.arange(4)))
    buf.save(tmp_path / "r.pt")
    with pytest.raises(ValueError, match="shape mismatch") as err:
        ReplayBuffer(**other).load(tmp_path / "r.pt")
    # Only a different number of reward terms means another version wrote it.
    assert ("written by another version" in str(err.value)) == (other["num_terms"] != TERMS)


def test_load_rejects_inconsistent_tensors():
    buf = make(6)
    buf.add_batch(*transitions(np.arange(4)))
    state = buf.state_dict()
    state["reward"] = state["reward"][:2]
    with pytest.raises(ValueError, match="'reward' has shape"):
        make(6).load_state_dict(state)


def test_clear_forgets_everything():
    buf = ReplayBuffer(10, 2, 1, 3)
    n = 4
    buf.add_batch(
        np.ones((n, 2)), np.ones((n, 1)), np.ones(n), np.ones((n, 3)), np.ones((n, 2)), np.zeros(n)
    )
    buf.clear()
    assert len(buf) == 0
    with pytest.raises(ValueError, match="empty"):
        buf.sample(2)


# ---------------------------------------------------------------------- n-step returns


def add_step(buf, ids, streams, terminated=(), ends=()):
    """One vector step: transition ``ids[i]`` from stream ``streams[i]``; ids in
    ``terminated`` end in a terminal state, ids in ``ends`` end their episode."""
    obs, action, reward, terms, next_obs, _ = transitions(ids)
    done = np.isin(ids, terminated).astype(np.float64)
    buf.add_batch(
        obs, action, reward, terms, next_obs, done,
        stream=np.asarray(streams), episode_end=np.isin(ids, ends) | (done > 0),
    )  # fmt: skip


def n_step_by_start(buf, n, gamma):
    reward = buf.stored().reward
    b = buf.sample_n_step(
        4000, buf.n_step_returns(n, gamma, reward), torch.Generator().manual_seed(0)
    )
    rows = zip(
        b.obs[:, 0].int().tolist(), b.reward.tolist(), b.next_obs[:, 0].tolist(),
        b.terminated.tolist(), b.discount.tolist(), strict=True,
    )  # fmt: skip
    return {i: (r, nxt, term, disc) for i, r, nxt, term, disc in rows}


def two_streams(last=6):
    """Two envs stored interleaved. Stream 0: episode 1, 2, 3, 4 (truncated), then 5 .. last
    (not finished); stream 1: 10, 20 (terminal), then 30. Rewards are 2 * id, actions -id."""
    buf = make(20)
    add_step(buf, [1, 10], [0, 1])
    add_step(buf, [2, 20], [0, 1], terminated=[20])
    add_step(buf, [3, 30], [0, 1])
    add_step(buf, [4], [0], ends=[4])
    for i in range(5, last + 1):
        add_step(buf, [i], [0])
    return buf


def test_n_step_follows_each_stream_to_its_episode_end():
    buf = two_streams()
    g = 0.5
    got = n_step_by_start(buf, 3, g)
    assert set(got) == {1, 2, 3, 4, 5, 6, 10, 20, 30}
    # (return, next_obs of the last step summed, terminated, discount gamma^m)
    assert got[1] == (2 + g * 4 + g * g * 6, 3.5, 0.0, g**3)
    assert got[2] == (4 + g * 6 + g * g * 8, 4.5, 0.0, g**3)
    assert got[3] == (6 + g * 8, 4.5, 0.0, g**2)  # truncated after 4: bootstraps from there
    assert got[4] == (8, 4.5, 0.0, g)
    assert got[5] == (10 + g * 12, 6.5, 0.0, g**2)  # 6 is the newest step of its stream
    assert got[10] == (20 + g * 40, 20.5, 1.0, g**2)  # the terminal step is summed, then stops
    assert got[20] == (40, 20.5, 1.0, g)
    assert got[30] == (60, 30.5, 0.0, g)


def test_one_step_sample_is_the_plain_sample_with_the_agents_gamma():
    buf = make(20)
    for i in range(8):
        add_step(buf, [i, 100 + i], [0, 1], ends=[7, 107])
    plain = buf.sample(64, torch.Generator().manual_seed(3))
    reward = buf.stored().reward - 1
    one = buf.sample_n_step(
        64, buf.n_step_returns(1, 0.9, reward), torch.Generator().manual_seed(3)
    )
    for k in ("obs", "action", "terms", "next_obs", "terminated"):
        assert torch.equal(getattr(plain, k), getattr(one, k))
    assert torch.equal(one.reward, plain.reward - 1)
    assert torch.allclose(one.discount, torch.full((64,), 0.9))


def test_n_step_chains_survive_the_ring_and_stop_at_a_cut():
    buf = make(4)
    for i in range(7):  # one episode of one stream; the ring keeps 3, 4, 5, 6
        add_step(buf, [i], [0])
    got = n_step_by_start(buf, 2, 1.0)
    assert set(got) == {3, 4, 5, 6}
    assert got[3] == (6 + 8, 4.5, 0.0, 1.0) and got[6] == (12, 6.5, 0.0, 1.0)
    buf.cut_streams()  # e.g. new envs: 7 follows nothing stored
    add_step(buf, [7], [0])
    assert n_step_by_start(buf, 2, 1.0)[6] == (12, 6.5, 0.0, 1.0)
    buf.clear()
    add_step(buf, [8], [0])
    add_step(buf, [9], [0])
    assert n_step_by_start(buf, 2, 1.0) == {8: (16 + 18, 9.5, 0.0, 1.0), 9: (18, 9.5, 0.0, 1.0)}


def test_n_step_links_are_saved_and_old_buffers_load_as_one_step(tmp_path):
    buf = make(10)
    for i in range(5):
        add_step(buf, [i], [0])
    buf.save(tmp_path / "replay.pt")
    restored = make(10)
    restored.load(tmp_path / "replay.pt")
    assert n_step_by_start(restored, 3, 0.5) == n_step_by_start(buf, 3, 0.5)
    old = buf.state_dict()
    del old["next_slot"]  # written before n-step returns existed
    restored.load_state_dict(old)
    assert n_step_by_start(restored, 3, 0.5) == n_step_by_start(restored, 1, 0.5)
    bad = buf.state_dict()
    bad["next_slot"][0] = 7  # points past the stored slots
    with pytest.raises(ValueError, match="next_slot"):
        make(10).load_state_dict(bad)


def test_stream_arguments_are_checked():
    buf = make(10)
    obs, action, reward, terms, next_obs, done = transitions([1, 2])
    with pytest.raises(ValueError, match="together"):
        buf.add_batch(obs, action, reward, terms, next_obs, done, stream=np.array([0, 1]))
    with pytest.raises(ValueError, match="distinct"):
        buf.add_batch(
            obs, action, reward, terms, next_obs, done,
            stream=np.array([0, 0]), episode_end=np.array([False, False]),
        )  # fmt: skip
    buf.add_batch(*transitions([1, 2]))
    with pytest.raises(ValueError, match="n_step"):
        buf.n_step_returns(0, 0.9, buf.stored().reward)
    with pytest.raises(ValueError, match="slot_reward"):
        buf.n_step_returns(3, 0.9, torch.zeros(5))


def test_n_step_returns_outdated_by_a_change_of_the_buffer_are_refused():
    """A table of returns is the buffer's as it was: sampling from it after rows were added,
    cleared, relabelled or loaded would pair starts with returns of other transitions."""
    buf = two_streams()
    changes = [
        lambda: add_step(buf, [7], [0]),
        lambda: buf.relabel(np.ones(buf.num_terms)),
        lambda: buf.load_state_dict(buf.state_dict()),
        buf.clear,
    ]
    for change in changes:
        if buf.size == 0:
            add_step(buf, [1], [0])
        returns = buf.n_step_returns(3, 0.5, buf.stored().reward)
        buf.sample_n_step(8, returns)
        change()
        with pytest.raises(ValueError, match="stale"):
            buf.sample_n_step(8, returns)


def test_a_stream_whose_last_row_was_overwritten_starts_a_new_chain():
    """Stream 0 writes, then stream 1 fills the whole ring: stream 0's next row must not be
    linked from a slot that now holds one of stream 1's rows."""
    buf = make(4)
    add_step(buf, [0], [0])
    for i in range(1, 5):
        add_step(buf, [i], [1])
    add_step(buf, [5], [0])
    got = n_step_by_start(buf, 2, 1.0)
    assert set(got) == {2, 3, 4, 5}
    assert got[2] == (4 + 6, 3.5, 0.0, 1.0) and got[4] == (8, 4.5, 0.0, 1.0)
    assert got[5] == (10, 5.5, 0.0, 1.0)


def test_bootstrap_action_is_the_one_applied_at_the_bootstrap_state():
    """Actions are -id, so they change along the chain. The masked dims of a target action
    must take the action applied at ``next_obs``: the successor's, where it is stored."""
    buf = two_streams(last=5)
    reward = buf.stored().reward
    b = buf.sample_n_step(
        4000, buf.n_step_returns(2, 0.5, reward), torch.Generator().manual_seed(0)
    )
    start = b.obs[:, 0].int().tolist()
    applied = dict(zip(start, (-b.next_action[:, 0]).int().tolist(), strict=True))
    # 1 -> 2 bootstraps at 3's state, where 3 was applied; 2 -> 3 at 4's. 3 -> 4 ends
    # (truncated): no step after 4 is stored, so 4's own action stands in; 5 has no
    # successor yet; 20 is terminal (its bootstrap is multiplied by 0 anyway).
    assert applied == {1: 3, 2: 4, 3: 4, 4: 4, 5: 5, 10: 20, 20: 20, 30: 30}
    one = buf.sample(4000, torch.Generator().manual_seed(0))
    applied = dict(zip(one.obs[:, 0].int().tolist(), (-one.next_action[:, 0]).int().tolist(),
                       strict=True))  # fmt: skip
    assert applied == {1: 2, 2: 3, 3: 4, 4: 4, 5: 5, 10: 20, 20: 20, 30: 30}


def test_keep_drops_rows_oldest_first_and_cuts_their_chains():
    buf = make(6)
    for i in range(8):  # one stream; the ring holds 2..7, oldest at slot ptr=2
        add_step(buf, [i], [0])
    assert stored_ids(buf) == [6, 7, 2, 3, 4, 5]
    rows = buf.stored().obs[:, 0] != 4  # drop 4: 3's chain then stops at 3
    assert buf.keep(rows) == 1
    assert stored_ids(buf) == [2, 3, 5, 6, 7]  # insertion order, so the ring overwrites 2 next
    got = n_step_by_start(buf, 3, 1.0)
    assert got[2] == (4 + 6, 3.5, 0.0, 1.0)  # 2 -> 3, then 4 is gone
    assert got[5] == (10 + 12 + 14, 7.5, 0.0, 1.0)
    add_step(buf, [8], [0])  # streams are cut: 8 follows nothing
    assert n_step_by_start(buf, 3, 1.0)[7] == (14, 7.5, 0.0, 1.0)
    add_step(buf, [9], [0])  # full again: the oldest, 2, goes first
    assert sorted(stored_ids(buf)) == [3, 5, 6, 7, 8, 9]
    with pytest.raises(ValueError, match="rows"):
        buf.keep(torch.ones(3, dtype=torch.bool))
